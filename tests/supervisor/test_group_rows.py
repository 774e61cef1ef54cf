"""The loop's row mapping (`EstimatorGroup`): segment rows → an estimator's input rows, into buffers
reused every cycle, with the values the straightforward indexing gives."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from crguard.segments import load_robot
from crguard.segments.chain import ChainRows
from crguard.supervisor.estimation import EstimatorGroup

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "reference.yaml"


def test_subset_and_chain_rows_equal_indexing_and_reuse_their_buffers() -> None:
    x = torch.arange(12, dtype=torch.float64).view(2, 6)
    tau = torch.arange(4, dtype=torch.float64).view(2, 2)
    sub = EstimatorGroup("jfd", None, [1], 2, None, None)  # type: ignore[arg-type]
    first = sub.take(x)
    assert torch.equal(first, x[[1]])
    x += 100.0  # the next cycle's values, in the same loop buffer
    again = sub.take(x)
    assert again.data_ptr() == first.data_ptr() and torch.equal(again, x[[1]])
    assert sub.take(tau).shape == (1, 2)  # another source, its own buffer

    everyone = EstimatorGroup("gmo", None, [0, 1], 2, None, None)  # type: ignore[arg-type]
    assert everyone.take(x) is x

    chain = ChainRows(load_robot(ROBOT).chain(), parent_row=1, child_row=0)
    grp = EstimatorGroup("gmo", None, [0, 1], 2, None, None, chain, n_strings=4)  # type: ignore[arg-type]
    for _ in range(2):
        assert torch.equal(grp.take(x), chain.to_chain(x))
        assert torch.equal(grp.take(tau), chain.to_chain(tau))
        out = torch.zeros(1, 12, dtype=torch.float64)
        grp.take_readings(x, out)
        expect = torch.cat([x[1, :4], x[0, :4], x[1, 4:], x[0, 4:]]).unsqueeze(0)
        assert torch.equal(out, expect)
        x -= 7.0


def test_skin_sample_reaches_the_estimator_rows() -> None:
    """The can_udp robot I/O maps each segment's disks to their slots of the skin sample: a
    disk flagged faulty or never heard from reports no contact, a non-finite force reads 0 N,
    and no sample at all is no contact anywhere; the group hands each row's disks to the
    estimator that reads the skin, in its rows' order."""
    import math

    import numpy as np

    from crguard.drivers.can_skin import SkinDiskState, SkinSample
    from crguard.drivers.can_udp_io import skin_disk_states
    from crguard.estimators.capabilities import ReadsSkin

    def disk(i: int, contact: bool, fault: bool, force: float) -> SkinDiskState:
        return SkinDiskState(i, 0, 0, 0.0, contact, fault, 0.0, force)

    states = (None, disk(1, True, True, 9.0), disk(2, True, False, math.nan),
              disk(3, True, False, 4.0))
    sample = SkinSample(1, 0, 0.0, tuple(bool(s and s.contact) for s in states),
                        (0.0,) * 4, tuple(s.force_n if s else math.nan for s in states), states)
    contact, force = np.ones(3, dtype=bool), np.ones(3)
    skin_disk_states(sample, (3, 2, 1), contact, force)
    assert contact.tolist() == [True, True, False]  # slot 1 is faulty
    assert force.tolist() == [4.0, 0.0, 9.0]
    skin_disk_states(None, (3, 2, 1), contact, force)
    assert not contact.any() and not force.any()

    class Sink(ReadsSkin):  # the group hands the skin only to an estimator that declares it
        def set_skin(self, contact: Any, force_n: Any) -> None:
            self.contact, self.force = np.array(contact), np.array(force_n)

    class Io:  # segment i's disk j: contact where i + j is even, force 10 i + j (N)
        def read_skin(self, i: int, contact: Any, force_n: Any) -> None:
            for j in range(contact.shape[0]):
                contact[j] = (i + j) % 2 == 0
                force_n[j] = 10.0 * i + j

    sink = Sink()
    grp = EstimatorGroup("skin_fusion", sink, [2, 0], 3, None, None)  # type: ignore[arg-type]
    grp.skin_contact = np.zeros((2, 3), dtype=bool)
    grp.skin_force = np.zeros((2, 3))
    grp.read_skin(Io())  # type: ignore[arg-type]
    assert sink.contact.tolist() == [[True, False, True], [True, False, True]]
    assert sink.force.tolist() == [[20.0, 21.0, 22.0], [0.0, 1.0, 2.0]]
