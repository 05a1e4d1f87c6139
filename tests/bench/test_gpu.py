"""`vxp bench gpu` on the CPU, in a fresh interpreter as benchmarks/gpu.sh starts it on a GPU machine: importing it
loads none of the libraries those machines lack, a run with them made unimportable writes every section of the
report with numbers, and it still loads none of them."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

from tests.conftest import TINY

REPOSITORY = Path(__file__).resolve().parents[2]
ABSENT_ON_GPU_MACHINES = ("open3d", "faiss", "spconv", "laspy")  # installed here, so the first check means something

# Test-only shrink: the suite's tiny image size and voxel stack (tests/conftest.py) and a 2-block ViT instead of the
# paper's networks, which take minutes per step on one CPU thread; the command's default stays the paper preset.
# Its voxels are coarser than TINY's (fewer per scan): bf16 and fp16 are emulated on a CPU.
VOXEL_SIZE = "cloud.voxel.voxel_size="
SHRINK = ([item for item in TINY if item.startswith(("image.", "cloud.")) and not item.startswith(VOXEL_SIZE)]
          + ["image.vit_depth=2", f"{VOXEL_SIZE}[1.2, 1.2, 0.6]"])

# In the child: import the command and list what it loaded; then make the four unimportable, as on a GPU machine
# (`import x` fails, importlib.util.find_spec says absent), run it, and list again.
CHILD = f"""
import json, sys
import torch
torch.set_num_threads(1)  # the suite's two workers share two cores
import vxp.bench.gpu
from vxp.cli import main

def loaded():
    absent = {ABSENT_ON_GPU_MACHINES!r}
    return sorted(n for n, m in sys.modules.items() if n.partition(".")[0] in absent and m is not None)

on_import = loaded()
for name in {ABSENT_ON_GPU_MACHINES!r}:
    sys.modules.setdefault(name, None)
rc = main(sys.argv[1:])
print(json.dumps({{"on_import": on_import, "rc": rc, "after_run": loaded()}}))
"""

SECTIONS = ["## Training steps", "## Precision parity", "## Eval encoders", "## TorchScript cloud encoder",
            "## ViT-S/8 image encoder", "## Against the paper"]
HEADERS = ("| stage ", "| encoder ", "| cloud encoder ", "| precision ", "| inference ", "|---")
NUMBER = r"\d+(\.\d+)?"
SCIENTIFIC = r"\d\.\d+e[-+]\d+"


def test_cpu_run_writes_every_section_and_imports_nothing_gpu_machines_lack(town: Path, tmp_path: Path) -> None:
    out = tmp_path / "gpu.md"
    # No warm-up call (and coarser voxels, SHRINK): bf16 and fp16 steps and parity passes are emulated on a CPU.
    options = ["bench", "gpu", "--data", str(town), "--device", "cpu", "--small", "--steps", "1", "--warmup", "0",
               "--bf16", "on", "--fp16", "on", "--quiet", "--out", str(out)]
    for item in SHRINK:
        options += ["--set", item]
    env = {**os.environ, "PYTHONPATH": str(REPOSITORY), "PYTHONUNBUFFERED": "1"}
    done = subprocess.run([sys.executable, "-c", CHILD, *options], cwd=REPOSITORY, env=env, capture_output=True,
                          check=False, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    outcome = json.loads(done.stdout.strip().splitlines()[-1])
    assert outcome == {"on_import": [], "rc": 0, "after_run": []}, done.stderr[-3000:]

    report = out.read_text()
    assert "failed" not in report.lower()
    assert "Machine: CPU " in report and f"torch {__import__('torch').__version__}" in report
    assert "spconv: not installed" in report and "Shrunk" in report
    assert "fp16 autocast: emulated on a CPU, timed (training steps)" in report
    assert [line for line in report.splitlines() if line.startswith("## ")] == SECTIONS
    for heading, body in zip(SECTIONS, report.split("\n## ")[1:]):
        rows = [line for line in body.splitlines() if line.startswith("| ") and not line.startswith(HEADERS)]
        assert rows, heading
        for row in rows:
            assert re.search(rf"\| {NUMBER} \|", row), row  # a measured figure in every row
    steps = report.split("## Training steps")[1].split("\n## ")[0]
    for stage in ("1 image", "2 local", "3 global"):
        for precision in ("fp32", "bf16", "fp16"):
            row = rf"\| {stage} \| {precision} \| \d+ \| {NUMBER} \| {NUMBER} \| {NUMBER} (images|scans) \| n/a \|"
            assert re.search(row, steps), (stage, precision)
    parity = report.split("## Precision parity")[1].split("\n## ")[0]
    assert "GradScaler" in parity
    for stage, output in (("1 image", "image descriptors"), ("2 local", "projected features"),
                          ("3 global", "cloud descriptors")):
        for precision, scale in (("bf16", "-"), ("fp16", "65536")):
            row = (rf"\| {stage} \| {precision} \| {output} \| (?P<error>{SCIENTIFIC}) \| (?P<cosine>-?{NUMBER}) \| "
                   rf"(?P<compared>\d+) of (?P<parameters>\d+) \| {scale} \|")
            found = re.search(row, parity)
            assert found, (stage, precision)
            error, cosine = float(found["error"]), float(found["cosine"])
            compared, parameters = int(found["compared"]), int(found["parameters"])
            assert 0 < error < 0.1 and 0.9 < cosine <= 1, (stage, precision, error, cosine)  # plausible, finite
            assert 0 < compared <= parameters, (stage, precision)
    assert re.search(rf"\| image, eager bf16, 1 per call \| {NUMBER} \| 7 \| {NUMBER}x \|", report)
    assert re.search(rf"\| scan, TorchScript fp32, 1 per call \| {NUMBER} \| 18 \| {NUMBER}x \|", report)


def test_refuses_a_folder_that_is_not_a_dataset(tmp_path: Path, capsys) -> None:
    from vxp.cli import main

    assert main(["bench", "gpu", "--data", str(tmp_path), "--device", "cpu", "--out", str(tmp_path / "r.md")]) == 2
    assert "is not a place dataset" in capsys.readouterr().err
