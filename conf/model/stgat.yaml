# Baseline STGAT (pedpnp.models.heads.baselines.stgat): GAT over actors, noise-driven LSTM decoder, samples -> KDE.
# Sizes are `scale=cpu`'s (those of _base.yaml, so every head gets the same budget); scale files override
# the shared keys (see pedpnp.models.heads.baselines.common for what each key sizes in this head).
_target_: pedpnp.models.heads.baselines.STGATHead
_partial_: true
state_channels: 32
emb_channels: 16      # per attention head, and the displacement embedding
message_channels: 64
scene_channels: 32    # unused by this head
rounds: 2             # GAT layers
actor_layers: 2
heads: 4
noise_dim: 16
train_samples: 20     # variety loss: best of k
eval_samples: 50      # samples per actor for the KDE
bandwidth: scott      # KDE bandwidth rule (scott | silverman | a scalar factor)
kde_min_std: 0.05     # m, added in quadrature to the kernel
neighbours: 6
radius: 32.0
subsample: 5
