"""A synthetic driving world: roads, agents, an expert ego, long-tail events and sensors,
generated straight into the sample schema (``cmmi-bench convert synthetic``)."""
