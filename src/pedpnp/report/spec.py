"""The paper's tables as data: which experiment fills each row, which ``metrics.json``
key fills each column, and which row every other row is tested against. :data:`TABLES` are the
four ATG4D tables (filled from SimTown), :data:`NUSCENES_TABLES` the supplement's two nuScenes
tables (filled from ``data=nuscenes``); :data:`TABLE_SETS` picks one by the pipeline's ``data``.
Both sets end with :data:`MECHANISM`, which the paper does not have: the scene output against
P_agg per row (overall AP and on the pedestrians missed at the operating point), compared within
each row over its seeds (``TableSpec.pairs``).

Rows name experiments (``conf/experiment/<name>.yaml``, trained with ``+experiment=<name>``),
which are also the folders of ``eval/`` (``eval/<experiment>/seed<k>/``) and the runs' MLflow
``experiment`` tag: the model names for the main and ablation tables (default loss and
curriculum), ``sagnn_w<λ1>-<λ2>-<λ3>-<λ4>`` for the loss rows (the paper's (1, 1, 1, 0.5) row is
plain ``sagnn``, whose ``conf/loss/default.yaml`` is that row), and for scheduled sampling plain
``sagnn`` (the default ``curriculum=paper``, as every other row) against ``sagnn_no_ss``
(``curriculum=none``: detections from the first step, the paper's "w/o SS"), the one row that
trains without scheduled sampling. params.yaml's experiment lists are exactly these rows'
experiments (:func:`experiments`; checked by ``tests/unit/runs/test_experiments.py``, with each
loss row's λ against its experiment's config). A row may name fallback experiments after its own;
a row filled by one says so in its table's footnote (:data:`FALLBACK_NOTES`).

Motion columns are the final-step values (``motion_*_final``): the paper reports "the final time
step predictions (7 s)". The main, ablation and scheduled-sampling tables end with
:data:`CV_OURS`, the constant-velocity reference on SA-GNN's own pairs, tested against SA-GNN like
every row. ACE and MCE are the steps-pooled ``scene_ace`` / ``scene_mce``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class Column:
    """One metric column: ``key`` in ``metrics.json``, shown times ``scale`` (100: AP in %)."""

    key: str
    header: str
    latex: str
    paper: str  # column of paper_tables.csv; "" where the paper has no such column
    scale: float = 1.0
    higher_is_better: bool = False


@dataclass(frozen=True)
class Row:
    """One paper row: filled by the first of ``experiments`` found in ``eval/``.

    ``motion_from`` (a reference row): the motion columns read ``<motion_from>_*`` instead of
    ``motion_*`` from that experiment's ``metrics.json`` (``reference_cv``: the constant-velocity
    reference, scored on that experiment's own true-positive pairs); its other columns are empty.
    """

    label: str
    latex: str
    experiments: tuple[str, ...]
    paper_model: str | None  # None: the paper has no such row (its cells show "—")
    lambdas: tuple[float, float, float, float] | None = None
    motion_from: str | None = None

    def key(self, column: Column) -> str | None:
        """The ``metrics.json`` key of ``column`` in this row (None: the row has no such cell)."""
        if self.motion_from is None:
            return column.key
        if column.key.startswith("motion_"):
            return self.motion_from + column.key.removeprefix("motion")
        return None


@dataclass(frozen=True)
class TableSpec:
    """A paper table: rows in the paper's order; ``reference`` indexes the row the others are
    tested against. The paper's block comes from ``paper_tables.csv`` rows of ``dataset`` (or,
    with ``paper_file = "detection_nuscenes"``, from ``paper_detection_nuscenes.csv``);
    ``paper_label`` names it in the headers and footnotes."""

    name: str
    caption: str
    rows: tuple[Row, ...]
    columns: tuple[Column, ...]
    reference: int
    dataset: str = "atg4d"
    paper_file: str = "tables"
    paper_label: str = "ATG4D"
    paper_note: str = "its ATG4D numbers (a different dataset)"
    #: within-row comparisons: for every row, column ``a`` against column ``b`` over its seeds
    pairs: tuple[tuple[Column, Column], ...] = ()

    @property
    def has_paper(self) -> bool:
        """Whether any column has a paper counterpart (else no paper block is shown)."""
        return any(c.paper for c in self.columns)

    @property
    def key_headers(self) -> tuple[str, ...]:
        """Leading label columns: the four λ for the loss table, the model otherwise."""
        return ("λ1", "λ2", "λ3", "λ4") if self.rows[0].lambdas else ("Model",)


def _c(
    key: str, header: str, latex: str, paper: str, scale: float = 1.0, up: bool = False
) -> Column:
    return Column(key, header, latex, paper, scale, up)


AVG_MAP = _c("scene_avg_map", "Avg. mAP", r"Avg. mAP$\uparrow$", "avg_map", 100.0, True)
FINAL_MAP = _c("scene_final_map", "Final mAP", r"Final mAP$\uparrow$", "final_map", 100.0, True)
ACE = _c("scene_ace", "ACE", r"ACE$\downarrow$", "ace")
MCE = _c("scene_mce", "MCE", r"MCE$\downarrow$", "mce")
NLL = _c("motion_nll_final", "NLL", r"NLL$\downarrow$", "nll")
EXP_RMSE = _c("motion_expected_rmse_final", "Exp. RMSE", r"Exp. RMSE$\downarrow$", "expected_rmse")
ARGMAX_RMSE = _c(
    "motion_argmax_rmse_final", "Argmax RMSE", r"Argmax RMSE$\downarrow$", "argmax_rmse"
)
MIN_RMSE = _c("motion_min_rmse_25_final", "MinRMSE@25", r"MinRMSE@25$\downarrow$", "min_rmse_25")
DET_03 = _c("det_ap_0.3", "det mAP@0.3m", r"mAP@0.3m$\uparrow$", "det_map_0.3m", 100.0, True)
DET_05 = _c("det_ap_0.5", "det mAP@0.5m", r"mAP@0.5m$\uparrow$", "det_map_0.5m", 100.0, True)
#: The nuScenes detection table's columns (``paper_detection_nuscenes.csv``): AP at 0.5 / 1 / 2 /
#: 4 m, needing ``metrics.ap_thresholds`` to hold these distances.
DET_NUSCENES = tuple(
    _c(f"det_ap_{d:g}", f"AP@{d:g}m", rf"AP@{d:g}m$\uparrow$", f"ap_{d:.1f}m", 100.0, True)
    for d in (0.5, 1.0, 2.0, 4.0)
)

FULL = (AVG_MAP, FINAL_MAP, ACE, MCE, NLL, EXP_RMSE, ARGMAX_RMSE, MIN_RMSE)
# The mechanism (no paper counterpart): the scene output against P_agg, overall and on the
# pedestrians the detector missed at the operating point, and what the operating point reached.
SCENE_MAP = _c("scene_avg_map", "scene Avg. mAP", r"scene Avg. mAP$\uparrow$", "", 100.0, True)
AGG_MAP = _c("agg_avg_map", "P_agg Avg. mAP", r"$P_{agg}$ Avg. mAP$\uparrow$", "", 100.0, True)
MISSED_SCENE = _c(
    "missed_scene_prob", "missed: scene p", r"missed: scene $p\uparrow$", "", 100.0, True
)
MISSED_AGG = _c(
    "missed_agg_prob", "missed: P_agg p", r"missed: $P_{agg}$ $p\uparrow$", "", 100.0, True
)
MISSED_SCENE_RECALL = _c(
    "missed_scene_recall",
    "missed: scene ≥0.5",
    r"missed: scene $\geq$0.5$\uparrow$",
    "",
    100.0,
    True,
)
MISSED_AGG_RECALL = _c(
    "missed_agg_recall",
    "missed: P_agg ≥0.5",
    r"missed: $P_{agg}\geq$0.5$\uparrow$",
    "",
    100.0,
    True,
)
MISSED_SCENE_AP = _c(
    "missed_scene_ap", "missed AP: scene", r"missed AP: scene$\uparrow$", "", 100.0, True
)
MISSED_AGG_AP = _c(
    "missed_agg_ap", "missed AP: P_agg", r"missed AP: $P_{agg}\uparrow$", "", 100.0, True
)
#: the false-alarm control of the missed mean: the same mean on empty cells as far from a detection
EMPTY_SCENE = _c(
    "missed_scene_prob_unoccupied", "empty ring: scene p", r"empty ring: scene $p$", "", 100.0
)
EMPTY_AGG = _c(
    "missed_agg_prob_unoccupied", "empty ring: P_agg p", r"empty ring: $P_{agg}$ $p$", "", 100.0
)
OP_RECALL = _c("op_recall", "det recall", r"det recall", "", 100.0, True)
OP_PRECISION = _c("op_precision", "det precision", r"det precision", "", 100.0, True)
OURS = Row("SA-GNN (Ours)", r"\textsc{SA-GNN} (Ours)", ("sagnn",), "sagnn")
#: The constant-velocity reference (an oracle: the true t0 velocity) on Ours' true positives: the
#: motion tables' sanity anchor (no paper counterpart).
CV_OURS = Row(
    "Const. velocity (oracle), SA-GNN's pairs",
    r"Const.\ velocity (oracle), \textsc{SA-GNN}'s pairs",
    ("sagnn",),
    None,
    motion_from="reference_cv",
)


def _lam(l1: float, l2: float, l3: float, l4: float, experiment: str) -> Row:
    lam = f"λ=({l1:g}, {l2:g}, {l3:g}, {l4:g})"
    return Row(lam, lam.replace("λ", r"$\lambda$"), (experiment,), "sagnn", (l1, l2, l3, l4))


TABLES: tuple[TableSpec, ...] = (
    TableSpec(
        "main",
        "Scene occupancy and motion forecasting evaluation (paper Table: ATG4D comparison)",
        (
            Row("STGAT", "STGAT", ("stgat",), "stgat"),
            Row("SocialSTGCNN", "SocialSTGCNN", ("social_stgcnn",), "social_stgcnn"),
            Row("SpAGNN", "SpAGNN", ("spagnn",), "spagnn"),
            Row("MultiPath", "MultiPath", ("multipath",), "multipath"),
            Row("DRF-Net", "DRF-Net", ("drfnet",), "drfnet"),
            OURS,
            CV_OURS,
        ),
        FULL,
        reference=5,
    ),
    TableSpec(
        "ablation",
        "Ablation study for scene occupancy and instance-level motion forecasting",
        (
            Row("FCN", "FCN", ("fcn",), "fcn"),
            Row("FCN+CoordConv", "FCN+CoordConv", ("fcn_coordconv",), "fcn_coordconv"),
            Row(
                "SA-GNN w/o scene",
                r"\textsc{SA-GNN} w/o scene",
                ("sagnn_no_scene",),
                "sagnn_no_scene",
            ),
            Row("SA-GNN w/o s2a", r"\textsc{SA-GNN} w/o s2a", ("sagnn_no_s2a",), "sagnn_no_s2a"),
            OURS,
            CV_OURS,
        ),
        FULL,
        reference=4,
    ),
    TableSpec(
        "lambdas",
        "Ablation study of the multi-task learning coefficients",
        (
            _lam(1.0, 1.0, 1.0, 1.0, "sagnn_w1-1-1-1"),
            _lam(1.0, 1.0, 0.5, 1.0, "sagnn_w1-1-0.5-1"),
            _lam(1.0, 1.0, 1.0, 0.5, "sagnn"),
            _lam(1.0, 1.0, 2.0, 1.0, "sagnn_w1-1-2-1"),
            _lam(1.0, 1.0, 1.0, 2.0, "sagnn_w1-1-1-2"),
        ),
        (AVG_MAP, ACE, NLL, EXP_RMSE, ARGMAX_RMSE, DET_03, DET_05),
        reference=2,
    ),
    TableSpec(
        "scheduled_sampling",
        "Ablation study for scheduled sampling (SS) of ground-truth vs. detection boxes",
        (
            Row(
                "SA-GNN w/o SS",
                r"\textsc{SA-GNN} w/o SS",
                ("sagnn_no_ss",),
                "sagnn_without_ss",
            ),
            Row("SA-GNN with SS (Ours)", r"\textsc{SA-GNN} with SS (Ours)", ("sagnn",), "sagnn"),
            CV_OURS,
        ),
        FULL,
        reference=1,
    ),
)

MECHANISM = TableSpec(
    "mechanism",
    "Scene output vs P_agg, overall and on the pedestrians missed at the operating point "
    "(no paper counterpart)",
    tuple(
        dataclasses.replace(r, paper_model=None)
        for r in (*TABLES[0].rows[:-2], *TABLES[1].rows[:-2], OURS)
    ),
    (
        SCENE_MAP,
        AGG_MAP,
        MISSED_SCENE_AP,
        MISSED_AGG_AP,
        MISSED_SCENE,
        MISSED_AGG,
        EMPTY_SCENE,
        EMPTY_AGG,
        MISSED_SCENE_RECALL,
        MISSED_AGG_RECALL,
        OP_RECALL,
        OP_PRECISION,
    ),
    reference=9,
    paper_note="none (the paper reports neither P_agg's AP nor the missed pedestrians' coverage)",
    pairs=(
        (SCENE_MAP, AGG_MAP),
        (MISSED_SCENE_AP, MISSED_AGG_AP),
        (MISSED_SCENE, MISSED_AGG),
        (EMPTY_SCENE, EMPTY_AGG),
        (MISSED_SCENE_RECALL, MISSED_AGG_RECALL),
    ),
)
TABLES = (*TABLES, MECHANISM)

_NUS_MAIN = TABLES[0]
#: nuScenes frames carry no velocities, so no constant-velocity row there.
_NUS_ROWS = tuple(r for r in _NUS_MAIN.rows if r.motion_from is None)
NUSCENES_TABLES: tuple[TableSpec, ...] = (
    TableSpec(
        "main",
        "[nuScenes] Scene occupancy and motion forecasting evaluation (paper supplement)",
        _NUS_ROWS,
        FULL,
        reference=_NUS_MAIN.reference,
        dataset="nuscenes",
        paper_label="nuScenes",
        paper_note="its nuScenes numbers (paper scale, 4 s horizon; ours: the copy and scale "
        "this pipeline ran on)",
    ),
    TableSpec(
        "detection",
        "[nuScenes] Detection AP at centre distances (paper supplement)",
        tuple(
            Row(r.label, r.latex, r.experiments, "paper_backbone_no_map" if r is OURS else None)
            for r in _NUS_ROWS
        ),
        DET_NUSCENES,
        reference=_NUS_MAIN.reference,
        paper_file="detection_nuscenes",
        paper_label="nuScenes detection",
        paper_note="its nuScenes detection table, in the SA-GNN row: the paper's backbone without "
        "the map stream (ours detect with it); its other rows are other detectors (PointPillars "
        "49.7 to CenterPoint 82.2 AP@0.5m), not these heads",
    ),
    MECHANISM,
)

#: The tables each ``data`` of the pipeline fills (``python -m pedpnp.cli.tables --data``).
TABLE_SETS: dict[str, tuple[TableSpec, ...]] = {"simtown": TABLES, "nuscenes": NUSCENES_TABLES}

#: Why a row was filled by a fallback experiment (the footnote's wording); no row of the current
#: tables names one.
FALLBACK_NOTES: dict[str, str] = {}


def table(name: str) -> TableSpec:
    """The spec called ``name`` (``main``, ``ablation``, ``lambdas``, ``scheduled_sampling``)."""
    for spec in TABLES:
        if spec.name == name:
            return spec
    raise KeyError(f"no table {name!r}; known: {[s.name for s in TABLES]}")


def experiments(specs: tuple[TableSpec, ...] | None = None) -> list[str]:
    """Every experiment a row of ``specs`` (default: every table set) names, first-seen order."""
    if specs is None:
        specs = tuple(s for tables in TABLE_SETS.values() for s in tables)
    seen: dict[str, None] = {}
    for spec in specs:
        for row in spec.rows:
            seen.update(dict.fromkeys(row.experiments))
    return list(seen)
