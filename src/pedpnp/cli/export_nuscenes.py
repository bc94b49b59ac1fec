"""``pedpnp-export-nuscenes`` (``python -m pedpnp.cli.export_nuscenes``): SimTown scenes as a
nuScenes-format database.

Simulates ``--scenes`` SimTown scenes (seeds ``--first-seed`` on, the default SimTown config with
``--frames`` frames per scene) and writes them under ``--out`` as
:mod:`pedpnp.data.nuscenes.export` describes: ``<version>/*.json``, ``samples/`` and ``sweeps/``
``LIDAR_TOP`` files. Read them back with ``data=nuscenes data.root=OUT data.version=VERSION
data.scene_splits=...`` (scene names ``scene-NNNN``, NNNN the seed). Exit status 2 when the
version folder already exists or an argument is out of range.

Example::

    python -m pedpnp.cli.export_nuscenes --out /tmp/simtown-nuscenes --scenes 4
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pedpnp.data.nuscenes.export import DEFAULT_VERSION, export_simtown
from pedpnp.data.simtown import SimConfig


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="pedpnp-export-nuscenes",
        description="Write SimTown scenes as a nuScenes-format database (tables, LIDAR_TOP "
        "keyframes and sweeps) that pedpnp's nuScenes reader and the nuscenes-devkit load.",
    )
    parser.add_argument("--out", type=Path, required=True, help="database root folder")
    parser.add_argument("--scenes", type=int, default=2, help="number of scenes (2)")
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first scene (0)")
    parser.add_argument("--frames", type=int, default=8, help="SimTown frames per scene (8)")
    parser.add_argument(
        "--version", default=DEFAULT_VERSION, help=f"version folder ({DEFAULT_VERSION})"
    )
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.frames < 1 or args.first_seed < 0:
        parser.error("--scenes and --frames must be at least 1, --first-seed at least 0")
    cfg = SimConfig(frames_per_scene=args.frames)
    seeds = range(args.first_seed, args.first_seed + args.scenes)
    try:
        counts = export_simtown(args.out, cfg, seeds, args.version)
    except FileExistsError as err:
        print(f"export-nuscenes: error: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote {counts['scene']} scenes, {counts['sample']} samples, {counts['sample_data']} "
        f"LIDAR_TOP files, {counts['sample_annotation']} pedestrian annotations to "
        f"{args.out / args.version}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
