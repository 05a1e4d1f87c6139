"""`vxp bench jpeg`: retrieval through the service's decode, whole against draft, on the tiny town with the export of
the tiny trained run."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from service.encoders import Encoders
from vxp.bench.jpeg import service_descriptors
from vxp.cli import main


def test_draft_decodes_at_the_scale_the_size_allows_and_agrees_with_the_whole_decode(artifacts, town) -> None:
    from model.data.format import read_dataset

    dataset = read_dataset(town)
    encoders = Encoders(artifacts, threads=1)
    jpegs = []
    for sample in dataset.samples[:4]:
        out = io.BytesIO()
        Image.open(sample.image).convert("RGB").resize((1280, 960)).save(out, "JPEG", quality=90)
        jpegs.append(out.getvalue())
    whole, whole_scales = service_descriptors(encoders, jpegs, draft=False)
    draft, draft_scales = service_descriptors(encoders, jpegs, draft=True)
    assert set(whole_scales) == {1.0} and set(draft_scales) == {0.125}  # 160 x 120 still fills the 64 x 48 input
    cosine = np.sum(whole * draft, 1) / (np.linalg.norm(whole, axis=1) * np.linalg.norm(draft, axis=1))
    assert cosine.min() > 0.99


def test_the_report_compares_both_decodes_per_size(artifacts, town, tmp_path) -> None:
    out = tmp_path / "jpeg.md"
    assert main(["bench", "jpeg", str(artifacts), "--dataset", str(town), "--sizes", "640x480", "--out", str(out)]) == 0
    row = next(line for line in out.read_text().splitlines() if line.startswith("| 640 x 480 |"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[1] == "1/8"  # decode scale: 80 x 60 still fills the 64 x 48 input
    whole, draft, change = float(cells[2]), float(cells[3]), float(cells[4])
    assert 0 <= whole <= 100 and 0 <= draft <= 100 and abs(change - (draft - whole)) < 0.11
    assert 0.9 < float(cells[7]) <= 1.0001
