"""The retrieval service (FastAPI): maps of geo-tagged places in FAISS indexes, queried by image or point cloud."""

import os

# OpenMP worker threads (FAISS's and torch's libgomp) otherwise spin for a while after every parallel region: between
# the requests of a lightly loaded server that doubled its CPU per image query (benchmarks/service-load.md). libgomp
# reads this once, when it is loaded, so it is set before anything in the service imports faiss or torch; a value
# already in the environment is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
