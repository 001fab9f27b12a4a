"""The names of the metrics' protocol variants: open-loop conventions, NAVSIM versions, the av2-api release.

Reports record them (``protocol_version``) and the command line declares its options with them
at start-up, so they live apart from the metrics and import neither NumPy, polars nor OpenCV:
``cmmi-bench --help`` and ``cmmi-bench table`` must not load a metric to name it. Everything,
the metrics included, imports these names from here.
"""

from __future__ import annotations

from enum import Enum

#: The av2-api release whose ``evaluate`` :mod:`cmmi_bench.metrics.av2_detection` reproduces.
AV2_API_VERSION = "0.3.6"


#: Scenes a NAVSIM evaluation scores per chunk (one Ray task each): bounds memory; the scores do
#: not depend on it. Here because ``eval navsim --chunk-scenes`` declares it as its default.
NAVSIM_BATCH_SCENES = 512


class Convention(str, Enum):
    """Which reference code's rules the nuScenes open-loop metrics follow."""

    UNIAD = "uniad"
    STP3 = "stp3"
    VAD = "vad"
    BEV_PLANNER = "bev-planner"
    OMNIDRIVE = "omnidrive"


class NavsimVersion(str, Enum):
    """Which NAVSIM scoring rules a CSV follows."""

    V1 = "v1"  # NAVSIM v1.1 PDMS
    V2 = "v2"  # NAVSIM v2 EPDMS
