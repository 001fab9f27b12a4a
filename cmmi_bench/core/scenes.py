"""Which samples of a converted dataset form NAVSIM scenes: the navtest scene filter.

The NAVSIM evaluator scores these scenes and ``cmmi-bench run --navtest`` predicts for them, so
both read the one rule here.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from cmmi_bench.core.schema import CONTEXT_SPLIT_SUFFIX
from cmmi_bench.core.store import Dataset

#: Logged history for v2 HC: the samples at -1.5, -1.0 and -0.5 s (``get_ego_past_trajectory(0, 1.5)``).
HISTORY_KEYFRAMES = 3


def navtest_tokens(dataset: Dataset) -> list[str]:
    """Tokens that form NAVSIM scenes, sorted: 1.5 s of logged history and 4 s of logged future.

    The navtest scene filter keeps frames with 4 history frames (the current one and the
    ``HISTORY_KEYFRAMES`` before it, linked by ``prev_token``) and the future the agent is
    scored over (every ``ego_future_valid``). Context frames (``split`` ending in
    :data:`~cmmi_bench.core.schema.CONTEXT_SPLIT_SUFFIX`: a converted NAVSIM log's frames around
    its filtered scenes) are never scenes themselves. The same filter serves v1 and v2, so
    both versions score the same scenes.
    """
    samples = dataset.scan("samples").select("token", "prev_token", "ego_future_valid", "split").collect()
    links = samples.select("token", "prev_token")
    samples = samples.filter(~pl.col("split").str.ends_with(CONTEXT_SPLIT_SUFFIX))
    chain = samples.select("token", pl.col("prev_token").alias("back"))
    for _ in range(HISTORY_KEYFRAMES - 1):
        # follow one more prev_token link; a missing sample ends the chain (null)
        chain = chain.join(links.rename({"token": "back", "prev_token": "next_back"}), on="back", how="left")
        chain = chain.select("token", pl.col("next_back").alias("back"))
    deep = chain.join(links.select(pl.col("token").alias("back")), on="back", how="semi")["token"]
    future = samples["ego_future_valid"].to_numpy().reshape(len(samples), -1).all(axis=1)
    complete = set(samples["token"].filter(pl.Series(np.asarray(future))).to_list())
    return sorted(t for t in deep.to_list() if t in complete)
