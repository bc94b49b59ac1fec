# Baseline DRF-Net (pedpnp.models.heads.baselines.drfnet): discrete residual flow over the actor grid.
# Sizes are `scale=cpu`'s (those of _base.yaml, so every head gets the same budget); scale files override
# the shared keys (see pedpnp.models.heads.baselines.common for what each key sizes in this head).
_target_: pedpnp.models.heads.baselines.DRFNetHead
_partial_: true
state_channels: 32
emb_channels: 16      # tiled per-actor vector
message_channels: 64
scene_channels: 32    # residual-flow CNN width
rounds: 2             # unused by this head (no interaction)
actor_layers: 2
flow_layers: 2
init_std: 0.5         # m, initial categorical around the actor
init_floor: -10.0
