"""bench.reproduce runs a configuration once, whatever names it goes by."""

from bench.reproduce import GROUPS, Experiment, experiments, shared_runs


def test_presets_that_coincide_share_one_run():
    exps = experiments([0, 1], list(GROUPS))
    runs = shared_runs(exps)
    shared = {e.name: runs[e].name for e in exps if runs[e] != e}
    assert shared == {
        f"presets-manyagent_ant_2x3-mappo-l-s{s}": f"presets-manyagent_ant_2x3-scal-mappo-l-k1-s{s}"
        for s in (0, 1)
    } | {
        f"presets-manyagent_ant_6x1-mappo-l-s{s}": f"kappa-manyagent_ant_6x1-scal-mappo-l-k5-s{s}"
        for s in (0, 1)
    } | {
        f"presets-manyagent_ant_6x1-scal-mappo-l-k1-s{s}": (
            f"kappa-manyagent_ant_6x1-scal-mappo-l-k1-s{s}"
        )
        for s in (0, 1)
    }


def test_what_differs_keeps_its_own_run():
    # HAPPO is MAPPO-L without the Lagrangian; IPPO-L would be Scal-MAPPO-L at κ = 0
    happo = Experiment("presets", "manyagent_ant_6x1", "happo", None, 0)
    mappo_l = Experiment("presets", "manyagent_ant_6x1", "mappo-l", None, 0)
    other_seed = Experiment("presets", "manyagent_ant_6x1", "mappo-l", None, 1)
    ippo_l = Experiment("x", "manyagent_ant_6x1", "ippo-l", None, 0)
    k0 = Experiment("kappa", "manyagent_ant_6x1", "scal-mappo-l", 0, 0)
    runs = shared_runs([happo, mappo_l, other_seed, k0, ippo_l])
    assert runs[happo] == happo and runs[mappo_l] == mappo_l and runs[other_seed] == other_seed
    assert runs[ippo_l] == k0
