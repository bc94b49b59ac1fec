# Shared by the five SA-GNN ablation configs: one head, switches decide what runs.
# Default sizes; every scale file (smoke, cpu, paper) overrides them.
_target_: pedpnp.models.heads.sagnn.SAGNNHead
_partial_: true
state_channels: 32    # D_s, actor node state width
emb_channels: 16      # F_emb output; F_actor sees 2 x this (paper: 2 x 96 = 192)
message_channels: 64  # D', vector message width (paper: 256)
scene_channels: 32    # D_S, scene node state width
rounds: 2             # K message-passing rounds: the paper does not give it
neighbours: 6         # k nearest (paper)
radius: 32.0          # m (paper)
actor_layers: 2       # 3x3 layers of O_actor
# F_actor's 1st conv split along its input channels: the receiver half F_emb(h_i) once per node,
# gathered per edge; only the warped sender half per edge. Same parameters, state_dict and outputs;
# false = the concatenated per-edge form (reference; benchmarks/sagnn_split.py compares the two).
shared_receiver: true
