# Per-actor FCN over rotated RoI features; no interaction; scene occupancy = P_agg.
_target_: pedpnp.models.heads.fcn.FCNHead
_partial_: true
width: 32
layers: 3
coordconv: false
