"""onboard.cpu: the control thread's CPU by part (clocks injected, so the figures are exact)."""

from __future__ import annotations

import threading

import pytest

from onboard import cpu

pytestmark = pytest.mark.unit


class _Clocks:
    """Per-thread clocks and a process clock that the test advances by hand."""

    def __init__(self) -> None:
        self.threads_s: dict[int, float] = {}
        self.process_s = 0.0

    def thread_s(self) -> float:
        return self.threads_s.get(threading.get_ident(), 0.0)

    def spend(self, s: float, *, other_threads_s: float = 0.0) -> None:
        """``s`` on the calling thread, ``other_threads_s`` on threads the account never sees."""
        me = threading.get_ident()
        self.threads_s[me] = self.threads_s.get(me, 0.0) + s
        self.process_s += s + other_threads_s

    def account(self) -> cpu.CpuAccount:
        return cpu.CpuAccount(thread_clock=self.thread_s, process_clock=lambda: self.process_s)


def test_parts_per_update_and_the_rest():
    c = _Clocks()
    acc = c.account()
    acc.measure("before", c.spend, 5.0)  # before start: not counted
    acc.start()
    for _ in range(4):
        acc.measure("core.predict", c.spend, 0.003)
        acc.measure("publish", c.spend, 0.001)
        c.spend(0.0005, other_threads_s=0.002)  # outside every part; receive threads busy
        acc.update_done()
    r = acc.report()
    assert r["updates"] == 4 and "before" not in r["parts"]
    assert r["parts"]["core.predict"] == {"calls": 4, "cpu_s": pytest.approx(0.012)}
    per = r["per_update_ms"]
    assert per["core.predict"] == pytest.approx(3.0)
    assert per["publish"] == pytest.approx(1.0)
    assert per["control_thread_other"] == pytest.approx(0.5)
    assert per["other_threads"] == pytest.approx(2.0)
    assert per["process"] == pytest.approx(6.5)
    assert "CPU per control update 6.50 ms over 4 updates" in cpu.summary_line(r)


def test_a_part_inside_another_is_not_counted_twice():
    c = _Clocks()
    acc = c.account()
    acc.start()

    def update() -> str:
        c.spend(0.001)
        acc.measure("publish", c.spend, 0.002)
        return "done"

    assert acc.measure("update", update) == "done"  # the result passes through
    acc.update_done()
    parts = acc.parts()
    assert parts["update"].cpu_s == pytest.approx(0.001)
    assert parts["publish"].cpu_s == pytest.approx(0.002)
    assert acc.report()["per_update_ms"]["control_thread_other"] == pytest.approx(0.0)


def test_a_failing_part_is_still_charged_and_raises():
    c = _Clocks()
    acc = c.account()
    acc.start()

    def boom() -> None:
        c.spend(0.004)
        raise RuntimeError("solver")

    with pytest.raises(RuntimeError, match="solver"):
        acc.measure("core.predict", boom)
    assert acc.parts()["core.predict"].cpu_s == pytest.approx(0.004)


def test_parts_measured_on_another_thread_are_left_to_other_threads():
    c = _Clocks()
    acc = c.account()
    acc.start()
    seen = []
    t = threading.Thread(target=lambda: seen.append(acc.measure("publish", lambda: 7)))
    t.start()
    t.join(timeout=5.0)
    assert seen == [7] and "publish" not in acc.parts()


def test_parts_of_other_threads_come_out_of_other_threads():
    c = _Clocks()
    acc = c.account()
    acc.measure_shared("receive.dispatch", c.spend, 1.0)  # before start, on the owner: nothing
    t = threading.Thread(target=acc.measure_shared, args=("receive.dispatch", c.spend, 1.0))
    t.start()
    t.join(timeout=5.0)  # before start, on another thread: nothing either
    acc.start()
    acc.measure_shared("publish", c.spend, 0.001)  # on the owner's thread: an own part
    acc.measure_shared("receive.dispatch", c.spend, 0.003)  # both sides: the two add up
    got = []

    def receiver() -> None:
        for _ in range(3):
            got.append(acc.measure_shared("receive.dispatch", c.spend, 0.002))
        c.spend(0.004)  # the transport's own work on that thread, outside the part

    threads = [threading.Thread(target=receiver) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=5.0)
    acc.update_done()
    r = acc.report()
    assert got == [None] * 6
    assert r["parts"]["publish"] == {"calls": 1, "cpu_s": pytest.approx(0.001)}
    assert r["parts"]["receive.dispatch"] == {"calls": 1, "cpu_s": pytest.approx(0.003)}
    assert r["other_thread_parts"]["receive.dispatch"] == {"calls": 6,
                                                           "cpu_s": pytest.approx(0.012)}
    per = r["per_update_ms"]
    assert per["receive.dispatch"] == pytest.approx(15.0)
    assert per["other_threads"] == pytest.approx(8.0)  # 2 x 4 ms outside the part
    assert per["control_thread_other"] == pytest.approx(0.0)
    assert per["process"] == pytest.approx(24.0)


def test_not_started_reports_no_update():
    r = _Clocks().account().report()
    assert r == {"version": cpu.REPORT_VERSION, "updates": 0, "started": False}
    assert cpu.summary_line(r) == "no control update flown"


def test_write_read_and_median_over_vehicles(tmp_path):
    reports = []
    for i, predict_s in enumerate((0.002, 0.004, 0.009)):
        c = _Clocks()
        acc = c.account()
        acc.start()
        acc.measure("core.predict", c.spend, predict_s)
        if i == 0:
            acc.measure("publish", c.spend, 0.001)  # the others never published
        acc.update_done()
        acc.write(tmp_path / f"v{i}" / "cpu.json")
        reports.append(cpu.read_report(tmp_path / f"v{i}" / "cpu.json"))
    med = cpu.median_per_update([*reports, {"version": cpu.REPORT_VERSION, "updates": 0}])
    assert med["core.predict"] == pytest.approx(4.0)  # the vehicle that flew nothing left out
    assert med["publish"] == pytest.approx(0.0)  # 1, 0, 0
    assert cpu.read_report(tmp_path / "missing.json") is None
    (tmp_path / "bad.json").write_text("{not json")
    assert cpu.read_report(tmp_path / "bad.json") is None
    (tmp_path / "old.json").write_text('{"version": 0}')
    assert cpu.read_report(tmp_path / "old.json") is None


def test_a_report_that_cannot_be_written_is_logged_not_raised(tmp_path, caplog):
    (tmp_path / "file").write_text("x")
    acc = _Clocks().account()
    acc.write(tmp_path / "file" / "cpu.json")  # a parent that is a file
    assert "cannot write the CPU report" in caplog.text
