"""The traffic ledger (cumulative counters over a run whose processes restart) and the
resource tally."""

from bus.keys import ProcessId
from coordinator.ledger import COLUMNS, TrafficLedger
from coordinator.resources import ResourceTally


def _rows(ledger: TrafficLedger, iteration: int) -> dict:
    return {(r[1], *r[2:5]): r[5:] for r in ledger.close_iteration(iteration)}


def test_counters_add_up_and_a_restarted_process_carries_its_earlier_life():
    ledger = TrafficLedger()
    ledger.begin()
    ledger.record("sim", [("out", "state", "*", 10, 1000, 800)])
    ledger.record("node_0", [("in", "state", "sim", 10, 1000, 800)])
    first = _rows(ledger, 1)
    assert first[("sim", "out", "state", "*")] == [10, 1000, 800, 1]
    # node_0 dies and restarts from iteration 1: it counts from zero again
    ledger.restarted("node_0", 1)
    ledger.begin()
    ledger.record("sim", [("out", "state", "*", 25, 2500, 2000)])  # still the same life
    ledger.record("node_0", [("in", "state", "sim", 12, 1200, 960)])
    second = _rows(ledger, 2)
    assert second[("sim", "out", "state", "*")] == [25, 2500, 2000, 1]
    assert second[("node_0", "in", "state", "sim")] == [22, 2200, 1760, 1]


def test_begin_forgets_an_iteration_that_was_cut_short():
    ledger = TrafficLedger()
    ledger.begin()
    ledger.record("node_1", [("in", "token", "node_0", 1, 100, 80)])
    ledger.begin()  # the iteration is done again after a recovery
    ledger.record("sim", [("out", "state", "*", 1, 10, 8)])
    assert {r[1] for r in ledger.close_iteration(3)} == {"sim"}


def test_resume_keeps_the_checkpointed_rows_carries_them_and_counts_a_start():
    rows = [
        dict(zip(COLUMNS, [it, "sim", "out", "state", "*", 10 * it, 100 * it, 80 * it, 1]))
        for it in (1, 2, 3)
    ]
    rows = [{k: str(v) for k, v in r.items()} for r in rows]
    ledger = TrafficLedger()
    kept = ledger.resume(rows, 2)
    assert [r["iteration"] for r in kept] == ["1", "2"] and ledger.starts == 2
    ledger.begin()
    ledger.record("sim", [("out", "state", "*", 5, 50, 40)])
    assert _rows(ledger, 3)[("sim", "out", "state", "*")] == [25, 250, 200, 2]


def test_process_ids_have_one_type_for_three_spellings():
    node = ProcessId.node(3)
    assert (str(node), node.name, node.reporter) == ("node/3", "node_3", "3")
    sim = ProcessId.simulator()
    assert (str(sim), sim.name, sim.reporter) == ("sim/0", "sim", "sim")
    assert ProcessId.from_token("node", "3") == node and ProcessId.from_reporter("sim") == sim
    assert ProcessId.from_token("node", "x") is None and ProcessId.from_token("who", "1") is None
    assert [p.name for p in ProcessId.everyone(2)] == ["sim", "node_0", "node_1"]


def test_the_resource_tally_takes_a_hosts_largest_counters_and_keeps_the_first_iteration():
    """Two agents of one host report its growing counters: the tally keeps the larger; the
    CPU split and refusals stay per agent; the first iteration's CPU is kept as it was."""
    tally = ResourceTally()
    for k, cpu in ((1, 10.0), (2, 30.0)):
        tally.begin({"peak_rss_mb": 100.0, "cpu_s": 1.0 * k, "cpu_zenoh_s": 0.1, "refused": {}})
        for agent, extra in ((0, 0.0), (1, 2.0)):
            report = {"peak_rss_mb": 200.0 + extra, "cpu_s": cpu + extra, "cpu_zenoh_s": 0.5}
            report |= {"cpu_split_s": {"critics": cpu / 2 + agent}, "refused": {"stale": agent}}
            tally.record_node(f"node_{agent}", "host_0", report)
        tally.record_process(
            "coordinator", {"peak_rss_mb": 50.0, "cpu_s": 3.0, "cpu_zenoh_s": 0.2}, {"replay": 1}
        )
        out = tally.close_iteration(k)
    assert out["iteration"] == 2 and out["cpu_s"]["host_0"] == 32.0
    assert out["peak_rss_mb"] == {"sim": 100.0, "host_0": 202.0, "coordinator": 50.0}
    assert out["cpu_split_s"] == {"node_0": {"critics": 15.0}, "node_1": {"critics": 16.0}}
    assert out["refused"]["node_1"] == {"stale": 1} and out["refused"]["coordinator"] == {
        "replay": 1
    }
    first = out["at_first_iteration"]
    assert first["iteration"] == 1 and first["cpu_s"]["host_0"] == 12.0
    assert first["cpu_split_s"]["node_0"] == {"critics": 5.0}
