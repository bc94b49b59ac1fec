# Baseline SpAGNN (pedpnp.models.heads.baselines.spagnn): vector GNN, pose-aware messages, one Gaussian per step.
# Sizes are `scale=cpu`'s (those of _base.yaml, so every head gets the same budget); scale files override
# the shared keys (see pedpnp.models.heads.baselines.common for what each key sizes in this head).
_target_: pedpnp.models.heads.baselines.SpAGNNHead
_partial_: true
state_channels: 32
emb_channels: 16      # relative-pose embedding of the messages
message_channels: 64  # node state / message width
scene_channels: 32    # unused by this head (no map-shaped CNN after the encoder)
rounds: 2             # message-passing rounds
actor_layers: 2
neighbours: 6
radius: 32.0
subsample: 5          # sub-points per cell and axis when discretising the Gaussians
min_std: 0.1          # m, floor of the predicted sigmas
