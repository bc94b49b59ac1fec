"""The five baselines of the paper, adapted to joint perception (see each module's docstring).

Every head shares :class:`~pedpnp.models.baselines.common.ActorEncoder` and returns ``P_agg`` as
its scene occupancy; output types are scored on the actor grid through
:mod:`pedpnp.metrics.discretize`.
"""

from pedpnp.models.baselines.common import ActorEncoder, BaselineHead
from pedpnp.models.baselines.drfnet import DRFNetHead
from pedpnp.models.baselines.multipath import AnchorBank, AnchorMixtureMotion, MultiPathHead, kmeans
from pedpnp.models.baselines.outputs import GridMotion, MixtureMotion, SampleMotion
from pedpnp.models.baselines.social_stgcnn import SocialSTGCNNHead
from pedpnp.models.baselines.spagnn import SpAGNNHead
from pedpnp.models.baselines.stgat import STGATHead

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
