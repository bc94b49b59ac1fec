# Baseline Social-STGCNN (pedpnp.models.heads.baselines.social_stgcnn): ST-GCN on an inverse-distance kernel, TXP-CNN.
# Sizes are `scale=cpu`'s (those of _base.yaml, so every head gets the same budget); scale files override
# the shared keys (see pedpnp.models.heads.baselines.common for what each key sizes in this head).
_target_: pedpnp.models.heads.baselines.SocialSTGCNNHead
_partial_: true
state_channels: 32
emb_channels: 16      # per-step node feature width
message_channels: 64
scene_channels: 32    # unused by this head
rounds: 2             # ST-GCN layers
actor_layers: 2
txp_layers: 3
temporal_kernel: 3
subsample: 5
min_std: 0.1
