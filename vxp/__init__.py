"""The top of the house: the `vxp` command line (cli.py), the demo launcher (demo.py) and the benchmark drivers
(bench/). Nothing in `common`, `model`, `export` or `service` imports it."""
