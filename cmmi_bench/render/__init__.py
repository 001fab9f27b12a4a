"""Pictures and recordings of datasets and runs: scene views, charts and MCAP export."""
