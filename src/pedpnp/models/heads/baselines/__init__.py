"""The five baselines of the paper, adapted to joint perception (see each module's docstring).

Every head shares :class:`~pedpnp.models.heads.baselines.common.ActorEncoder` and returns ``P_agg`` as
its scene occupancy; output types are scored on the actor grid through
:mod:`pedpnp.models.motion.discretize`.
"""

from pedpnp.models.heads.baselines.common import ActorEncoder, BaselineHead
from pedpnp.models.heads.baselines.drfnet import DRFNetHead
from pedpnp.models.heads.baselines.multipath import (
    AnchorBank,
    AnchorMixtureMotion,
    MultiPathHead,
    kmeans,
)
from pedpnp.models.heads.baselines.social_stgcnn import SocialSTGCNNHead
from pedpnp.models.heads.baselines.spagnn import SpAGNNHead
from pedpnp.models.heads.baselines.stgat import STGATHead
from pedpnp.models.motion.categorical import GridMotion
from pedpnp.models.motion.mixture import MixtureMotion
from pedpnp.models.motion.samples import SampleMotion

__all__ = [
    "ActorEncoder",
    "AnchorBank",
    "AnchorMixtureMotion",
    "BaselineHead",
    "DRFNetHead",
    "GridMotion",
    "MixtureMotion",
    "MultiPathHead",
    "STGATHead",
    "SampleMotion",
    "SocialSTGCNNHead",
    "SpAGNNHead",
    "kmeans",
]
