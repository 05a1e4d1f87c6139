"""What sits on top of the packages and what they share: the `vxp` command line (cli.py), the demo launcher
(demo.py), the benchmark drivers (bench/), and fsio.py, the file-system safety that `model` and `service` both use.
Nothing in `model`, `export` or `service` imports `vxp` but `vxp.fsio`."""
