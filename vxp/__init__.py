"""What sits on top of the packages and what they share: the `vxp` command line (cli.py), the demo launcher
(demo.py), the benchmark drivers (bench/), and what the others share: fsio.py (file-system safety) and host.py
(the machine's CPU and cores). Nothing in `model`, `export` or `service` imports `vxp` but those two."""
