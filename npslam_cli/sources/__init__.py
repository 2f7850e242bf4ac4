"""Where measurement logs come from: recordings (ingest/), the authors' datasets (datasets/), the simulations."""
