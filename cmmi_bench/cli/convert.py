"""``cmmi-bench convert SOURCE ...``: one subcommand per source dataset adapter."""

from __future__ import annotations

import typer

from cmmi_bench.cli.common import register_pending

app = typer.Typer(
    name="convert",
    help="Convert a source dataset into the cmmi-bench sample schema (a folder of Parquet tables).",
    no_args_is_help=True,
)

_PENDING = {
    "synthetic": ("Generate a synthetic driving world straight into the schema", 3),
    "nuscenes": ("nuScenes / Lyft Level 5 devkit tables (v1.0-mini, -trainval, -test)", 4),
    "nuscenes-infos": ("mmdetection3d nuScenes info pickles (v1.1 and legacy layouts)", 4),
    "av2": ("Argoverse 2 sensor dataset logs", 4),
    "navsim": ("NAVSIM / OpenScene log pickles with nuPlan map GeoPackages", 4),
    "bench2drive": ("Bench2Drive clips and CARLA leaderboard result files", 4),
    "mcap": ("MCAP recordings (ROS 2 CDR, Foxglove schemas)", 4),
}
for _name, (_summary, _issue) in _PENDING.items():
    register_pending(app, _name, _summary, _issue)
