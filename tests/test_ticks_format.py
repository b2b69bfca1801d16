"""The compact Ticks message (docs/log-format.md): compact-2 carries the solve's cost, dof and
worst sensor; compact-1 blocks (written before those columns) still decode."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from hexapose.replay import format as fmt
from hexapose.solvers.codes import WORST_CODES

_RES9 = {k: 0.0 for k in ("L1", "L2", "L3", "L4", "L5", "L6", "t1_1", "t2_1", "t1_2")}  # 9 measurements: dof 3

#: Three ticks: a unique solve, an inconsistent one naming L3, a tick without data.
RECORDS = [
    (1700000000000000000, {"tick": 1, "sample": 7, "status": "unique", "status_code": 0, "valid": True, "fresh": True, "solve_time_s": 25e-6, "latency_s": 180e-6, "age_s": 0.0,
                           "solution": {"status": "unique", "method": "six_angles", "cost": 3.5, "residuals": _RES9, "worst": None}}),
    (1700000000002000000, {"tick": 2, "sample": 8, "status": "inconsistent", "status_code": 3, "valid": False, "fresh": True, "solve_time_s": 40e-6, "latency_s": 200e-6, "age_s": 0.0,
                           "solution": {"status": "inconsistent", "method": "six_angles", "cost": 812.25, "residuals": _RES9, "worst": "L3"}}),
    (1700000000004000000, {"tick": 3, "sample": None, "status": "no_data", "status_code": 6, "valid": False, "fresh": False}),
]  # fmt: skip

#: The Ticks message of RECORDS as hexapose wrote it before compact-2 (tick_row and
#: encode_ticks_block of main at 23a8061, layout "compact-1"): ten columns, nothing after age_ns.
COMPACT_1_BLOCK = bytes.fromhex(
    "00010000030000000000000000002a36fe9c971780844836fe9c971700096736fe9c971703000000010000000200000003000000"
    "030000000700000008000000ffffffff0300000000030600030000000d0c0000030000000003ff00030000000101ff0003000000"
    "a8610000409c0000ffffffff030000000000000020bf020000000000400d03000000000000000000000000800300000000000000"
    "00000000ffffffff"
)


def _ros2(text: str, data: bytes) -> object:
    """Decode a Ticks message with mcap-ros2-support (no hexapose code) and schema text `text`."""
    schema = Schema(id=1, name=fmt.TICKS_NAME, encoding="ros2msg", data=text.encode())
    return DecoderFactory().decoder_for("cdr", schema)(data)


def _old_schema() -> str:
    """The compact-1 schema text: today's without the columns compact-2 added at the end."""
    lines = fmt.TICKS_MSG.splitlines(True)
    return "".join(lines[: len(lines) - len(fmt.TICK_COLUMNS_2)])


def test_compact_2_block_carries_cost_dof_and_worst_for_an_independent_reader() -> None:
    rows = [fmt.tick_row(t, r) for t, r in RECORDS]
    msg = fmt.encode_ticks_block(rows)
    m = _ros2(fmt.TICKS_MSG, msg)
    assert list(m.tick) == [1, 2, 3] and list(m.status_code) == [0, 3, 6]  # type: ignore[attr-defined]
    assert list(m.cost[:2]) == [3.5, 812.25] and math.isnan(m.cost[2])  # type: ignore[attr-defined]
    assert list(m.dof) == [3, 3, fmt.NO_CODE]  # type: ignore[attr-defined]
    assert list(m.worst) == [fmt.NO_CODE, WORST_CODES["L3"], fmt.NO_CODE]  # type: ignore[attr-defined]
    cols = fmt.decode_ticks_block(msg)
    assert cols["cost"].dtype == np.float32 and cols["cost"][:2].tolist() == [3.5, 812.25]
    recs = fmt.tick_records(cols)
    assert recs[1][1]["solution"]["worst"] == "L3" and recs[1][1]["solution"]["cost"] == 812.25 and recs[1][1]["solution"]["dof"] == 3
    assert recs[0][1]["solution"]["worst"] is None and "solution" not in recs[2][1]
    assert fmt.COMPACT == "compact-2" and set(fmt.COMPACT_LAYOUTS) == {"compact-1", "compact-2"}


def test_compact_1_block_of_the_old_encoder_still_decodes() -> None:
    cols = fmt.decode_ticks_block(COMPACT_1_BLOCK)
    assert cols["tick"].tolist() == [1, 2, 3] and cols["sample"].tolist() == [7, 8, -1] and cols["status_code"].tolist() == [0, 3, 6]
    assert cols["solve_ns"].tolist() == [25000, 40000, fmt.NO_U32] and cols["latency_ns"].tolist() == [180000, 200000, fmt.NO_I64]
    assert np.isnan(cols["cost"]).all() and (cols["dof"] == fmt.NO_CODE).all() and (cols["worst"] == fmt.NO_CODE).all()
    recs = fmt.tick_records(cols)
    assert recs[1][1]["status"] == "inconsistent" and recs[1][1]["solution"]["worst"] is None and recs[1][1]["solution"]["cost"] is None
    # the old layout is still what TICK_COLUMNS_1 writes (the tests' compact-1 logs), and what the old schema text decodes
    rows = [fmt.tick_row(t, r) for t, r in RECORDS]
    assert fmt.encode_ticks_block(rows, fmt.TICK_COLUMNS_1) == COMPACT_1_BLOCK
    m = _ros2(_old_schema(), COMPACT_1_BLOCK)
    assert list(m.tick) == [1, 2, 3] and not hasattr(m, "cost")  # type: ignore[attr-defined]


def test_compact_2_block_follows_the_documented_byte_layout() -> None:
    """The three columns after age_ns, each a uint32 length aligned to 4 and then its elements
    (float32 aligned to 4, uint8 unaligned): docs/log-format.md."""
    rows = [fmt.tick_row(t, r) for t, r in RECORDS]
    msg = fmt.encode_ticks_block(rows)
    assert msg[: len(COMPACT_1_BLOCK)] == COMPACT_1_BLOCK  # compact-1 is a prefix of compact-2
    pos = len(COMPACT_1_BLOCK) - 4  # body offset (CDR aligns from byte 4); the old block ends aligned to 4
    body = msg[4:]
    n = 3
    assert pos % 4 == 0 and struct.unpack_from("<I", body, pos)[0] == n
    cost = struct.unpack_from("<3f", body, pos + 4)
    pos += 4 + 4 * n
    assert struct.unpack_from("<I", body, pos)[0] == n and list(body[pos + 4 : pos + 4 + n]) == [3, 3, 255]
    pos = (pos + 4 + n + 3) & ~3
    assert struct.unpack_from("<I", body, pos)[0] == n and list(body[pos + 4 : pos + 4 + n]) == [255, WORST_CODES["L3"], 255]
    assert len(body) == pos + 4 + n
    assert cost[:2] == (3.5, 812.25) and math.isnan(cost[2])


@pytest.mark.parametrize("residuals, dof", [(None, fmt.NO_CODE), ({}, 0), (_RES9, 3), ({f"x{i}": 0.0 for i in range(300)}, 254)])
def test_dof_of_a_solve_is_its_measurements_minus_six(residuals: dict | None, dof: int) -> None:
    sol = {"status": "unique", "method": "lengths_only", "cost": 1.0}
    if residuals is not None:
        sol["residuals"] = residuals
    row = fmt.tick_row(0, {"tick": 1, "status": "unique", "fresh": True, "solution": sol})
    assert row[len(fmt.TICK_COLUMNS_1) + 1] == dof
    assert fmt.tick_row(0, {"tick": 1, "status": "unique", "solution": {**sol, "dof": 5}})[len(fmt.TICK_COLUMNS_1) + 1] == 5


def test_a_worst_name_outside_the_table_and_a_missing_cost_are_none() -> None:
    row = fmt.tick_row(0, {"tick": 1, "status": "inconsistent", "solution": {"status": "inconsistent", "worst": "L99", "cost": None}})
    cols = fmt.decode_ticks_block(fmt.encode_ticks_block([row]))
    assert cols["worst"].tolist() == [fmt.NO_CODE] and np.isnan(cols["cost"]).all()
