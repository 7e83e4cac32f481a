"""The traffic ledger: cumulative counters over a run whose processes restart."""

from bus.keys import ProcessId
from coordinator.ledger import COLUMNS, TrafficLedger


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
