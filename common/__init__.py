"""The bottom of the house: what every package shares and nothing else. fsio.py (atomic, durable writes and folder
locks), host.py (the machine's CPU and cores) and report.py (Markdown tables and benchmark reports). It imports
nothing of the project, so `model`, `export`, `service` and `vxp` may all import it without importing each other."""
