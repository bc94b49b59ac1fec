# Two-stream PIXOR-style backbone; the paper's sizes (scale files shrink them).
_target_: pedpnp.models.backbone.TwoStreamBackbone
_partial_: true
lidar_widths: [32, 64, 128, 256]
lidar_layers: [2, 2, 3, 6]
map_widths: [16, 32, 64, 128]
map_layers: [2, 2, 3, 3]
strides: [1, 2, 2, 2]
header_width: 256
header_layers: 4
