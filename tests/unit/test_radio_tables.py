"""Tables keyed by what radios send stay bounded: a flood of made-up EUIs joining costs counters,
not memory (the MAC's refusal warnings, the tags heard without a slot)."""

from server import logs
from server.logs import LogOnce
from server.mac import UNASSIGNED_MEMORY
from tests.unit.test_mac import EUI0, make_mac


def test_log_once_remembers_a_bounded_number_of_kinds_least_recent_out(caplog):
    import logging

    caplog.set_level(logging.DEBUG)
    warn = LogOnce(logging.getLogger("t"), max_kinds=3)
    for kind in ("a", "b", "a", "c", "d", "a", "b"):
        warn(kind, "trouble %s", kind)
    levels = [(r.getMessage()[-1], r.levelname) for r in caplog.records]
    # "a" kept warm by use; "b" was least recently seen when "d" came, so it warns again
    assert levels == [("a", "WARNING"), ("b", "WARNING"), ("a", "DEBUG"), ("c", "WARNING"), ("d", "WARNING"),
                      ("a", "DEBUG"), ("b", "WARNING")]
    assert len(warn) == 3


async def test_a_join_flood_of_made_up_euis_is_counted_not_remembered():
    mac = make_mac()
    mac.allow_join = lambda eui: False  # join = "registered" and none of them is
    await mac.start()
    try:
        n = logs.MAX_KINDS + 2 * UNASSIGNED_MEMORY + 500
        for i in range(n):
            mac.gateway.join(EUI0 + 0x10000 + i)
        c = mac.status()["counters"]
        assert c["joins_rejected"] == n
        assert len(mac._warn) <= logs.MAX_KINDS and len(mac._unassigned) <= UNASSIGNED_MEMORY
        assert mac.status()["tags"] == {}
    finally:
        await mac.stop()
