"""Test-suite settings: the suite runs on 2 cores with two pytest-xdist workers, so each worker uses one torch
thread (two threads per worker oversubscribe the cores; spconv's CPU kernels are also only exact single-threaded)."""

import torch

torch.set_num_threads(1)
