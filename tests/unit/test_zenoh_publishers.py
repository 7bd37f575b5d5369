"""The publishers a Zenoh session keeps declared (``zenoh_transport._Publishers``): declared
at a key's DECLARE_AFTER_PUTS-th put (used from the next), at most MAX_PUBLISHERS, the least recently used evicted."""

from __future__ import annotations

import pytest

from onboard.transport import zenoh_transport as zt

pytestmark = pytest.mark.unit


class _Declared:
    def __init__(self, key: str) -> None:
        self.key = key


def _take(pubs: zt._Publishers, key: str, made: list[str]):
    def declare(k: str) -> _Declared:
        made.append(k)
        return _Declared(k)

    return pubs.take(key, declare)  # type: ignore[arg-type]


def test_a_key_goes_through_the_session_until_its_nth_put_then_through_one_publisher() -> None:
    pubs, made = zt._Publishers(), []
    for _ in range(zt.DECLARE_AFTER_PUTS - 1):
        assert _take(pubs, "a/x", made) == (None, [])
    # declared at the nth put, which still goes through the session (the new publisher may not
    # know its subscribers yet); through the publisher from the next one on
    assert _take(pubs, "a/x", made) == (None, []) and made == ["a/x"]
    pub, evicted = _take(pubs, "a/x", made)
    assert isinstance(pub, _Declared) and pub.key == "a/x" and evicted == []
    for _ in range(50):  # the same publisher from then on, declared once
        assert _take(pubs, "a/x", made)[0] is pub
    assert made == ["a/x"] and len(pubs) == 1


def test_one_off_keys_declare_nothing_and_their_memory_is_bounded() -> None:
    pubs, made = zt._Publishers(), []
    for i in range(3 * zt.MAX_COUNTED_KEYS):
        assert _take(pubs, f"a/x/to/_{i}_", made) == (None, [])
    assert made == [] and len(pubs) == 0
    assert len(pubs._puts) <= zt.MAX_COUNTED_KEYS


def test_at_most_max_publishers_stay_declared_the_least_recently_used_goes() -> None:
    pubs, made = zt._Publishers(), []
    n = zt.MAX_PUBLISHERS + 3
    evicted_all = []
    for i in range(n):
        for _ in range(zt.DECLARE_AFTER_PUTS):
            if i == 5:  # key 0 used again: the most recent, kept
                _take(pubs, "k/0", made)
            _, evicted = _take(pubs, f"k/{i}", made)
            evicted_all.extend(evicted)
    assert len(pubs) == zt.MAX_PUBLISHERS
    gone = [p.key for p in evicted_all]
    assert gone == ["k/1", "k/2", "k/3"]  # the oldest uses, not k/0
    assert _take(pubs, "k/0", made)[0].key == "k/0"
    assert _take(pubs, "k/1", made) == (None, [])  # evicted: counted anew
    assert len(pubs.clear()) == zt.MAX_PUBLISHERS and len(pubs) == 0


def test_a_declaration_that_fails_leaves_the_put_to_the_session_and_counts_anew() -> None:
    pubs = zt._Publishers()

    def refuse(key: str) -> object:
        raise RuntimeError("session closing")

    for _ in range(zt.DECLARE_AFTER_PUTS):
        assert pubs.take("a/x", refuse) == (None, [])  # type: ignore[arg-type]
    assert len(pubs) == 0
    made: list[str] = []
    for _ in range(zt.DECLARE_AFTER_PUTS):
        _take(pubs, "a/x", made)
    assert made == ["a/x"] and len(pubs) == 1


def test_a_zenoh_runtime_set_in_the_environment_is_named_in_a_warning(monkeypatch, caplog):
    """Zenoh reads ZENOH_RUNTIME once per process; the software was measured only with the
    defaults, so a session opened with it set says so (and with it unset says nothing)."""
    monkeypatch.delenv(zt.ZENOH_RUNTIME_ENV, raising=False)
    with caplog.at_level("WARNING", logger=zt.log.name):
        zt._warn_runtime_env()
    assert not caplog.records
    monkeypatch.setenv(zt.ZENOH_RUNTIME_ENV, "(app: (worker_threads: 1))")
    with caplog.at_level("WARNING", logger=zt.log.name):
        zt._warn_runtime_env()
    assert len(caplog.records) == 1
    assert "ZENOH_RUNTIME='(app: (worker_threads: 1))' is set" in caplog.records[0].getMessage()
