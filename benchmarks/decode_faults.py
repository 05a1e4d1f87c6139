"""Figures of benchmarks/service-faults.md, "Decode isolation and memory budget": hostile uploads against the
service in this process (FastAPI's TestClient, the tiny test encoders of tests/service/conftest.py), each scenario in
a fresh subprocess so that its peak RSS (VmHWM) is its own.

    PYTHONPATH=$PWD python benchmarks/decode_faults.py            # every scenario, a Markdown table on stdout
    PYTHONPATH=$PWD python benchmarks/decode_faults.py SCENARIO   # one: las, png8-threads, png8-workers, overhead, bomb

- las: a 3 KB LAS whose header says number_of_vlrs = 0xFFFFFFFF, sent to /v1/encode with the default settings (laspy
  loops over the count; the decode worker's deadline or memory cap stops it). Time to the answer, RSS before/after.
- png8-threads / png8-workers: 8 concurrent /v1/encode of a 7000 x 7000 grey PNG; decoded in the server's threads
  as on main (VXP_DECODE_WORKERS=0, no budget) or in 2 workers under a 1 GiB budget. Peak RSS of the server process.
- overhead: the median of 200 /v1/encode of one 1242 x 375 PNG and of one KITTI-sized .bin (120,000 points),
  in-process vs 2 workers, side by side.
- bomb: the listing of a tar.gz of 2 GiB of zeros (some 2 MB) with the unpack ratio check, and without it (as main).
"""

from __future__ import annotations

import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image

MIB = 1 << 20
SCENARIOS = ("las", "png8-threads", "png8-workers", "overhead", "bomb")


def rss(key: str = "VmRSS") -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    return 0


def client(folder: Path, **env: str):
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings
    from tests.service.conftest import build_artifacts, wait_ready

    artifacts = folder / "artifacts"
    if not artifacts.exists():
        build_artifacts(artifacts)
    store = folder / f"store-{len(list(folder.glob('store-*')))}"
    environ = {"VXP_ARTIFACTS": str(artifacts), "VXP_STORE": str(store), "VXP_THREADS": "1",
               **{f"VXP_{k.upper()}": v for k, v in env.items()}}
    test_client = TestClient(create_app(Settings.from_env(environ)), raise_server_exceptions=False)
    test_client.__enter__()
    wait_ready(test_client)
    return test_client


def encode(test_client, data: bytes, name: str):
    return test_client.post("/v1/encode", files={"file": (name, data)})


def hostile_las() -> bytes:
    import laspy

    las = laspy.create(point_format=0, file_version="1.2")
    las.x, las.y, las.z = np.arange(10.0), np.arange(10.0), np.arange(10.0)
    buffer = io.BytesIO()
    las.write(buffer)
    data = bytearray(buffer.getvalue())
    data[100:104] = (0xFFFFFFFF).to_bytes(4, "little")  # number_of_vlrs
    return bytes(data)


def big_png() -> bytes:
    buffer = io.BytesIO()
    Image.new("L", (7000, 7000)).save(buffer, format="PNG")
    return buffer.getvalue()


def scenario(name: str, folder: Path) -> dict[str, object]:
    if name == "las":
        data = hostile_las()
        test_client = client(folder)
        assert encode(test_client, io_png(), "warm.png").status_code == 200
        before = rss()
        start = time.perf_counter()
        response = encode(test_client, data, "vlrs.las")
        seconds = time.perf_counter() - start
        return {"bytes": len(data), "status": response.status_code, "error": response.json().get("error"),
                "seconds": round(seconds, 2), "rss_before_mib": before // MIB, "rss_after_mib": rss() // MIB}
    if name.startswith("png8"):
        env = ({"decode_workers": "0", "decode_budget_bytes": str(1 << 40)} if name == "png8-threads"
               else {"decode_workers": "2", "decode_budget_bytes": str(1024 * MIB)})
        test_client = client(folder, **env)
        assert encode(test_client, io_png(), "warm.png").status_code == 200
        baseline, data = rss(), big_png()
        start = time.perf_counter()
        with ThreadPoolExecutor(8) as threads:
            statuses = [r.status_code for r in threads.map(lambda _: encode(test_client, data, "big.png"), range(8))]
        return {"png_bytes": len(data), "statuses": sorted(statuses), "seconds": round(time.perf_counter() - start, 2),
                "baseline_mib": baseline // MIB, "peak_mib": rss("VmHWM") // MIB,
                "after_mib": rss() // MIB}
    if name == "overhead":
        rng = np.random.default_rng(0)
        png = io.BytesIO()
        Image.fromarray(rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8)).save(png, format="PNG")
        cloud = np.hstack([rng.uniform([1, -20, -3], [40, 20, 10], (120_000, 3)), rng.uniform(0, 1, (120_000, 1))])
        files = {"png": (png.getvalue(), "frame.png"), "bin": (cloud.astype("<f4").tobytes(), "scan.bin")}
        clients = {"in-process": client(folder, decode_workers="0"), "2 workers": client(folder, decode_workers="2")}
        result: dict[str, object] = {}
        for kind, (data, filename) in files.items():
            for label, test_client in clients.items():
                times = []
                for _ in range(200):
                    start = time.perf_counter()
                    assert encode(test_client, data, filename).status_code == 200
                    times.append(time.perf_counter() - start)
                result[f"{kind} {label} median ms"] = round(1e3 * statistics.median(times), 2)
        return result
    if name == "bomb":
        import tarfile

        from service import archives

        path = folder / "bomb.tar.gz"

        class Zeros:
            left = 2048 * MIB

            def read(self, size: int) -> bytes:
                size = min(size, self.left)
                self.left -= size
                return bytes(size)

        with tarfile.open(path, "w:gz") as archive:
            info = tarfile.TarInfo("zeros.npy")
            info.size = Zeros.left
            archive.addfile(info, Zeros())  # type: ignore[arg-type]
            manifest = b"file,northing,easting\nzeros.npy,0,0\n"
            info = tarfile.TarInfo("places.csv")
            info.size = len(manifest)
            archive.addfile(info, io.BytesIO(manifest))
        result = {"archive_bytes": path.stat().st_size}
        for label, ratio in (("with the ratio check", archives.MAX_UNPACK_RATIO), ("without (as main)", 1 << 40)):
            archives.MAX_UNPACK_RATIO = ratio
            start = time.perf_counter()
            try:
                outcome = f"{len(archives.list_members(path, 100_000, 8192 * MIB))} members listed"
            except Exception as err:  # noqa: BLE001 - the refusal is the figure
                outcome = f"{type(err).__name__}: {err}"
            result[label] = {"seconds": round(time.perf_counter() - start, 2), "outcome": outcome}
        return result
    raise SystemExit(f"unknown scenario {name!r}; one of {', '.join(SCENARIOS)}")


def io_png() -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", (64, 48), (10, 20, 30)).save(buffer, format="PNG")
    return buffer.getvalue()


def main() -> None:
    if len(sys.argv) > 1:
        with tempfile.TemporaryDirectory() as folder:
            print(json.dumps(scenario(sys.argv[1], Path(folder))))
        os._exit(0)  # the TestClients' lifespans are left to the process's end
    lscpu = subprocess.run(["lscpu"], check=False, capture_output=True, text=True).stdout.splitlines()
    cpu = next((line.split(":", 1)[1].strip() for line in lscpu if line.startswith("Model name")), "?")
    print(f"`PYTHONPATH=$PWD python benchmarks/decode_faults.py`, {time.strftime('%Y-%m-%d')}, {cpu},"
          f" {os.cpu_count()} cores\n")
    for name in SCENARIOS:
        run = subprocess.run([sys.executable, __file__, name], check=False, capture_output=True, text=True)
        figures = run.stdout.strip().splitlines()[-1] if run.returncode == 0 else run.stderr[-2000:]
        print(f"- {name}: {figures}")


if __name__ == "__main__":
    main()
