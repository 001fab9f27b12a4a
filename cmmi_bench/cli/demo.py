"""``cmmi-bench demo``: the main job, end to end on the embedded ``data_samples/``.

The command's options only; the job is :mod:`cmmi_bench.cli.demo_job`, imported when it runs
(it loads torch, the models and every metric, which the rest of the CLI must start without).
"""

from pathlib import Path

import typer

#: ``data_samples/`` beside the package in a source checkout (editable install).
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "data_samples"


def demo(
    data: Path = typer.Option(
        DEFAULT_DATA, "--data", help="Dataset folder, or a folder of datasets (default: data_samples/)."
    ),
    out: Path = typer.Option(
        Path("runs/demo"), "--out", help="Folder for the runs, reports and figures of each stage."
    ),
) -> None:
    """Run the main job end to end on the embedded default data (data_samples/).

    For each dataset: validate and summarise it; train tiny CMMI and the WAM-Flow-style DFM
    planner for one epoch per stage (a pipeline check on CPU, not trained models); run them on
    the NAVSIM scenes of the val split at 1..5 denoising steps, CMMI's refinement ablations
    (no-prior, no-drcm, no-srcm, no-smooth) on its checkpoint, and constant velocity; score every
    run and the logged expert with NAVSIM v1.1 PDMS, the main runs with v2 EPDMS and the nuScenes
    open-loop protocol, CMMI's boxes and BEV maps with the nuScenes detection and BEVFusion
    segmentation protocols; print the paper's navsim-v1, abl-refine and navsim-v2 tables with
    these measured rows; draw the speed-tradeoff figure and one sample's picture. Everything goes
    to OUT/<dataset>/ (train/, runs/, eval/, figures/). Then, where DATA holds trained/ (as
    data_samples/ does), run its trained checkpoints of cmmi, dfm and ego-mlp and constant velocity
    on its curated scenes (trained/navtest-mini/, never trained on), score them and the expert
    with NAVSIM v1.1 and v2 and print both tables with these rows (OUT/trained/).
    """
    from cmmi_bench.cli.demo_job import run_demo

    run_demo(data, out)
