"""The loop's row mapping (`_Group`): segment rows → an estimator's input rows, into buffers
reused every cycle, with the values the straightforward indexing gives."""

from __future__ import annotations

from pathlib import Path

import torch

from crguard.segments import load_robot
from crguard.segments.chain import ChainRows
from crguard.supervisor.service import _Group

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "reference.yaml"


def test_subset_and_chain_rows_equal_indexing_and_reuse_their_buffers() -> None:
    x = torch.arange(12, dtype=torch.float64).view(2, 6)
    tau = torch.arange(4, dtype=torch.float64).view(2, 2)
    sub = _Group("jfd", None, [1], 2, None, None)  # type: ignore[arg-type]
    first = sub.take(x)
    assert torch.equal(first, x[[1]])
    x += 100.0  # the next cycle's values, in the same loop buffer
    again = sub.take(x)
    assert again.data_ptr() == first.data_ptr() and torch.equal(again, x[[1]])
    assert sub.take(tau).shape == (1, 2)  # another source, its own buffer

    everyone = _Group("gmo", None, [0, 1], 2, None, None)  # type: ignore[arg-type]
    assert everyone.take(x) is x

    chain = ChainRows(load_robot(ROBOT).chain(), parent_row=1, child_row=0)
    grp = _Group("gmo", None, [0, 1], 2, None, None, chain, n_strings=4)  # type: ignore[arg-type]
    for _ in range(2):
        assert torch.equal(grp.take(x), chain.to_chain(x))
        assert torch.equal(grp.take(tau), chain.to_chain(tau))
        out = torch.zeros(1, 12, dtype=torch.float64)
        grp.take_readings(x, out)
        expect = torch.cat([x[1, :4], x[0, :4], x[1, 4:], x[0, 4:]]).unsqueeze(0)
        assert torch.equal(out, expect)
        x -= 7.0
