"""The admission layer (service/admission.py): a weighted budget with slots; 413 for a cost over the budget, 503 with
Retry-After when the budget is full. Costs are given, and no test waits on the clock (wait_seconds 0)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from service.admission import Admission
from service.errors import Busy, TooLarge
from tests.service.conftest import png_bytes


def test_a_cost_over_the_budget_is_413_naming_the_setting() -> None:
    admission = Admission(100, None, 0.0, "VXP_SOME_BUDGET")
    with pytest.raises(TooLarge, match="VXP_SOME_BUDGET") as refused, admission.admit(101, "decoding a.png"):
        pass
    assert refused.value.status == 413 and "decoding a.png" in refused.value.message


def test_costs_share_the_budget_and_a_full_one_is_503_with_retry_after() -> None:
    admission = Admission(100, None, 0.0, "VXP_SOME_BUDGET")
    with admission.admit(60, "first"), admission.admit(40, "second"):
        assert admission.used == 100
        with pytest.raises(Busy) as busy, admission.admit(1, "third"):
            pass
        assert busy.value.status == 503 and busy.value.headers["Retry-After"] == "1"
        assert "VXP_SOME_BUDGET" in busy.value.message
    assert admission.used == 0
    with admission.admit(100, "the whole budget, once the others are done"):
        pass


def test_slots_bound_the_holders_whatever_their_cost() -> None:
    admission = Admission(100, 1, 0.0, "VXP_SOME_BUDGET")
    with admission.admit(1, "first"), pytest.raises(Busy), admission.admit(1, "second"):
        pass
    with admission.admit(1, "second, later"):
        pass


def test_the_budget_is_released_when_the_work_fails() -> None:
    admission = Admission(100, None, 0.0, "VXP_SOME_BUDGET")
    with pytest.raises(ValueError), admission.admit(100, "failing"):
        raise ValueError("the decode failed")
    assert admission.used == 0


def test_a_full_decode_budget_answers_503_with_retry_after(make_client) -> None:
    client = make_client(decode_wait_seconds="0")
    decodes = client.app.state.retrieval.decodes
    with decodes.admit(decodes.budget, "a decode holding the whole budget"):
        response = client.post("/v1/encode", files={"file": ("x.png", png_bytes(0))})
    assert response.status_code == 503, response.text
    assert response.headers["retry-after"] == "1"
    assert "VXP_DECODE_BUDGET_BYTES" in response.json()["error"]
    assert client.post("/v1/encode", files={"file": ("x.png", png_bytes(0))}).status_code == 200


def test_a_patient_holder_waits_for_room_instead_of_503() -> None:
    admission = Admission(100, None, 0.0, "VXP_SOME_BUDGET")
    admitted = threading.Event()

    def patient() -> None:
        with admission.admit(100, "a bulk job's row", patient=True):
            admitted.set()

    with admission.admit(100, "a query"):
        waiter = threading.Thread(target=patient)
        waiter.start()
        assert not admitted.wait(0.2)  # still waiting, not refused
    waiter.join(timeout=30)
    assert admitted.is_set()


def test_a_compressed_las_costs_the_points_its_header_announces() -> None:
    import struct

    from common.manifest import Camera
    from service.decoding import CLOUD_BYTES_PER_BYTE, LAZ_BYTES_PER_POINT, ImageFit, decode_cost
    from tests.service.formats_util import las_bytes

    identity = tuple(tuple(float(i == j) for j in range(4)) for i in range(4))
    fit = ImageFit(32, 24, Camera(32, 24, 0.5, 0.5, 0.5, 0.5, identity))
    points = np.random.default_rng(0).uniform(0, 10, (100, 4))
    laz = bytearray(las_bytes(points, compress=True))
    assert decode_cost(bytes(laz), fit) == max(len(laz) * CLOUD_BYTES_PER_BYTE, 100 * LAZ_BYTES_PER_POINT)
    struct.pack_into("<I", laz, 107, 50_000_000)  # a compressed file's point count cannot be checked by its size
    assert decode_cost(bytes(laz), fit) == 50_000_000 * LAZ_BYTES_PER_POINT
    plain = las_bytes(points)
    assert decode_cost(plain, fit) == len(plain) * CLOUD_BYTES_PER_BYTE
