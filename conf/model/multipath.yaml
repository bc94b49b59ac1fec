# Baseline MultiPath (pedpnp.models.heads.baselines.multipath): k-means anchors, anchor CE + per-step Gaussian offsets.
# Sizes are `scale=cpu`'s (those of _base.yaml, so every head gets the same budget); scale files override
# the shared keys (see pedpnp.models.heads.baselines.common for what each key sizes in this head).
_target_: pedpnp.models.heads.baselines.MultiPathHead
_partial_: true
state_channels: 32
emb_channels: 16      # unused by this head
message_channels: 64  # per-actor feature and MLP width
scene_channels: 32    # unused by this head
rounds: 2             # unused by this head (no interaction)
actor_layers: 2
num_anchors: 16       # K
anchor_batches: 16    # anchors: k-means over the futures of the first 16 training batches, then frozen
kmeans_iters: 50
subsample: 5
min_std: 0.1
