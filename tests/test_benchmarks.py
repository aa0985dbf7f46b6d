"""The benchmark harness end to end on quick settings (the full runs are opt-in: -m slow)."""
import json

import pytest
import torch

from benchmarks import ablation, cells, fit_fields, synthesis
from nlc.analysis import critical_points, local_minima
from nlc.fields import FIELDS
from nlc.vnets import VNet
from systems import Box
from systems.paper import fig1_roots


class FieldV(VNet):
    def __init__(self, fn):
        super().__init__(2)
        self.fn = fn
        self.dummy = torch.nn.Parameter(torch.zeros((), dtype=torch.float64))

    def _forward(self, x):
        return self.fn(x) + 0 * self.dummy


@pytest.mark.parametrize("name,minima", [("a_single_pole", 0), ("b_three_minima", 2), ("c_nine_minima", 8)])
def test_detectors_count_the_analytic_fields_minima(name, minima):
    box = Box((-1.0, -1.0), (1.0, 1.0))
    found = local_minima(FieldV(FIELDS[name]), box, points_per_axis=201, exclude_radius=0.05)
    assert len(found) == minima
    P, Q = fig1_roots()
    for p in found:  # at the closed-form locations {0, +-Q}^2
        assert all(min(abs(abs(c) - Q), abs(c)) < 1e-6 for c in p.x)
    if name == "a_single_pole":
        assert critical_points(FieldV(FIELDS[name]), box, exclude_radius=0.05) == []


def test_synthesis_quick_grid_writes_tables_and_skips_finished_cells(tmp_path, capsys, short_simulation):
    # one V back end through the cegis loop and a recipe (wei2023 takes the recipes' path too,
    # tests/test_trainers.py runs it): every row, partition and re-run rule is there
    argv = ["--quick", "--out", str(tmp_path), "--systems", "scalar_fig1", "--vnets", "polarnet",
            "--trainers", "cegis", "wei2025", "--verify-max-boxes", "3000"]
    assert synthesis.main(argv) == 0
    table = (tmp_path / "table_scalar_fig1.md").read_text()
    for trainer in ("cegis", "wei2025"):
        assert f"| polarnet | {trainer} |" in table
    for line in table.splitlines():  # falsifier clean, stalled, counterexamples, diverged/error partition the runs
        if line.startswith("| polarnet"):
            cols = [c.strip() for c in line.strip("|").split("|")]
            parts = [tuple(map(int, c.split("/"))) for c in cols[3:7]]
            assert sum(k for k, _ in parts) == parts[0][1] == 1, line
    rows = (tmp_path / "results.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2
    assert list((tmp_path / "figures").glob("*.png"))
    capsys.readouterr()
    assert synthesis.main(argv) == 0
    assert "0 cells to run (2 already finished)" in capsys.readouterr().out

    # --reanalyse recomputes the detectors' entries from the saved networks: a corrupted
    # summary gets back what the run itself found, and the change is reported
    summ = next(tmp_path.glob("cells/*__polarnet__*/summary.json"))
    original = json.loads(summ.read_text())
    bogus = {"x": [0.5], "kind": "stable", "value": 0.0, "eigenvalues": [-1.0]}
    n_eq, n_crit = len(original["spurious_equilibria"]), len(original["critical_points"])
    summ.write_text(json.dumps(dict(original, spurious_equilibria=original["spurious_equilibria"] + [bogus],
                                    critical_points=original["critical_points"] + [bogus])))
    assert synthesis.main(["--reanalyse", "--out", str(tmp_path)]) == 0
    assert (f"{summ.parent.name}: equilibria {n_eq + 1} -> {n_eq}, critical points {n_crit + 1} -> {n_crit}"
            in capsys.readouterr().out)
    again = json.loads(summ.read_text())
    for key in ("spurious_equilibria", "critical_points"):
        assert [p["x"] for p in again[key]] == pytest.approx([p["x"] for p in original[key]], abs=1e-9)
    assert [p["V"] for p in again["spurious_equilibria"]] == pytest.approx([p["V"] for p in original["spurious_equilibria"]])
    assert again["status"] == original["status"]
    assert synthesis.main(["--reanalyse", "--out", str(tmp_path / "nowhere")]) == 2

    # a fresh clone has the bundle and no cell folders: the same tables, and nothing re-runs
    tables = {p.name: p.read_text() for p in tmp_path.glob("*.md")}
    csv_before = (tmp_path / "results.csv").read_text()
    assert len((tmp_path / cells.BUNDLE).read_text().splitlines()) == 2
    (tmp_path / "cells").rename(tmp_path.parent / f"{tmp_path.name}-folders")
    capsys.readouterr()
    assert synthesis.main(argv) == 0
    assert "0 cells to run (2 already finished)" in capsys.readouterr().out
    assert {p.name: p.read_text() for p in tmp_path.glob("*.md")} == tables
    assert (tmp_path / "results.csv").read_text() == csv_before
    # a second command on the same folder (a partial re-run) is named beside the first
    assert synthesis.main(argv + ["--seeds", "1"]) == 0
    header = (tmp_path / "table_scalar_fig1.md").read_text().splitlines()[2]
    first = "python -m benchmarks.synthesis " + " ".join(argv)
    assert header == f"Commands, one after the other (each runs the cells not yet finished): `{first}`, then `{first} --seeds 1`"


def _cell(root, name, status, history="iteration,loss\n0,1.0\n"):
    d = root / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"system": name.split("/")[-1].split("__")[0]}))
    (d / "history.csv").write_text(history)
    (d / "summary.json").write_text(json.dumps({"status": status}))
    return d


def test_cell_bundle_round_trips_and_the_folder_on_disk_wins(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("root") / "grid"
    assert cells.pack(tmp_path) is None and cells.finished(tmp_path) == {}
    a = _cell(tmp_path, "cells/a__cegis__polarnet__s0", "certified")
    _cell(tmp_path, "v1/b__cegis__polarnet__s1", "stalled", history="iteration,loss\n0,2.5\n1,0.5\n")
    _cell(tmp_path, "cells/unfinished__cegis__polarnet__s0", "x").joinpath("summary.json").unlink()
    cells.pack(tmp_path)
    lines = (tmp_path / cells.BUNDLE).read_text().splitlines()
    assert [json.loads(line)["cell"] for line in lines] == ["cells/a__cegis__polarnet__s0", "v1/b__cegis__polarnet__s1"]
    finished = [tmp_path / "cells/a__cegis__polarnet__s0", tmp_path / "v1/b__cegis__polarnet__s1"]
    files = {f: f.read_text() for d in finished for f in d.iterdir()}
    for f in files:
        f.unlink()
    assert cells.unpack(tmp_path) == finished
    for f, text in files.items():  # the same content (the JSON may be laid out differently)
        got = f.read_text()
        assert json.loads(got) == json.loads(text) if f.suffix == ".json" else got == text
    assert cells.unpack(tmp_path) == []  # a folder that is there is left alone
    (a / "summary.json").write_text(json.dumps({"status": "unknown"}))  # re-run on disk: the folder wins
    assert cells.finished(tmp_path)["cells/a__cegis__polarnet__s0"] == {"status": "unknown"}
    assert cells.grids(tmp_path.parent) == [tmp_path]
    (tmp_path / cells.BUNDLE).write_text("{not json\n")
    with pytest.raises(ValueError, match=r"cells.jsonl, line 1: not a cell record .*git checkout"):
        cells.finished(tmp_path)


def test_synthesis_on_a_dask_local_cluster(tmp_path, short_simulation):  # its workers are threads: the fixture reaches them
    distributed = pytest.importorskip("dask.distributed", reason="dask[distributed] is in the dev extra")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        argv = ["--quick", "--out", str(tmp_path), "--systems", "scalar_fig1", "--vnets", "polarnet",
                "--trainers", "cegis", "--verify-max-boxes", "3000", "--scheduler", cluster.scheduler_address]
        assert synthesis.main(argv) == 0
    s = json.loads(next(tmp_path.glob("cells/*/summary.json")).read_text())
    assert s["status"] in ("certified", "falsifier_clean", "unknown", "budget_exhausted", "stalled", "counterexamples")


def test_stress_cells_pretrain_on_the_multi_minimum_field():
    # the stress scenario's cell config, and the pre-training it asks for: V fits the field
    from nlc.config import RunConfig
    from nlc.risk import pretrain_v
    import nlc.vnets
    import systems
    cfg = RunConfig.from_dict(synthesis.cell_config("paper_eq12", "polarnet", "cegis", 0, quick=True,
                                                    stress="c_nine_minima"))
    assert cfg.loop.pretrain_target == "field:c_nine_minima" and cfg.loop.pretrain_steps == 300
    system, vnet = systems.make("paper_eq12"), nlc.vnets.make("polarnet", 2)
    x = system.domain.sample(4096, torch.Generator().manual_seed(1), dtype=torch.float32)
    target = FIELDS["c_nine_minima"](x)
    with torch.no_grad():
        before = float(((vnet(x) - target) ** 2).mean())
    pretrain_v(system, vnet, None, cfg, torch.Generator().manual_seed(0))  # the field needs no controller
    with torch.no_grad():
        after = float(((vnet(x) - target) ** 2).mean())
    assert after < 0.5 * before


@pytest.mark.slow  # the fast test above covers the config and the pre-training; this is the whole cell
def test_stress_scenario_starts_from_a_multi_minimum_fit(tmp_path):
    argv = ["--quick", "--stress", "--out", str(tmp_path), "--systems", "paper_eq12", "--vnets", "polarnet",
            "--trainers", "cegis", "--verify-time", "5"]
    assert synthesis.main(argv) == 0
    cfg = json.loads(next(tmp_path.glob("cells/*polarnet*/config.json")).read_text())
    assert cfg["loop"]["pretrain_target"] == "field:c_nine_minima"


def test_fit_fields_quick(tmp_path):
    assert fit_fields.main(["--quick", "--out", str(tmp_path), "--steps", "60", "--vnets", "polarnet", "mlp",
                            "--fields", "a_single_pole", "c_nine_minima"]) == 0
    table = (tmp_path / "fit_table.md").read_text()
    assert "| c_nine_minima | polarnet |" in table
    assert (tmp_path / "fig3.png").stat().st_size > 10_000
    rows = (tmp_path / "fit_results.csv").read_text().splitlines()
    polar = [r for r in rows if ",polarnet," in r]
    assert all(r.split(",")[4] == "0" for r in polar)  # PolarNet never has a minimum away from 0


@pytest.mark.parametrize("script,argv,match", [
    (synthesis, ["--systems", "paper_eq13"], "unknown system 'paper_eq13'. Did you mean 'paper_eq12'?"),
    (synthesis, ["--vnets", "polarnett"], "unknown V network 'polarnett'. Did you mean 'polarnet'?"),
    (synthesis, ["--set", "loop.regio=box"], "unknown config key 'loop.regio'. Did you mean 'loop.region'?"),
    (synthesis, ["--set", "loopregion"], "--set expects KEY=VALUE, got 'loopregion'"),
    (fit_fields, ["--vnets", "polar"], "unknown V network 'polar'"),
    (fit_fields, ["--fields", "e_none"], "unknown field 'e_none'; available: a_single_pole"),
])
def test_benchmark_scripts_reject_unknown_names_with_one_message(script, argv, match, tmp_path, capsys):
    assert script.main(["--quick", "--out", str(tmp_path / "out"), *argv]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # nothing written before the names are checked


def test_synthesis_settings_apply_to_every_cell_after_the_recipe():
    cfg = synthesis.cell_config("cartpole", "sos_eth", "cegis", 2, settings=[
        "loop.region=sublevel", "controller.params.keep_linearization=true", "system.params.domain=[0.5,0.5,0.5,0.5]"])
    assert cfg["loop"]["region"] == "sublevel" and cfg["controller"] == {"params": {"keep_linearization": True}}
    assert cfg["system"] == {"name": "cartpole", "params": {"domain": [0.5, 0.5, 0.5, 0.5]}}
    assert cfg["vnet"] == "sos_eth" and cfg["seed"] == 2


def test_ablation_variants_are_config_changes_and_combine():
    cfg = ablation.config("paper_eq12", "polarnet", 3, "lower_bound_0.1+lqr_start+loop.n_initial=100")
    assert cfg["loss"] == {"lower_bound_rate": 0.1} and cfg["controller"]["name"] == "lqr_mlp"
    assert cfg["loop"] == {"n_initial": 100} and cfg["seed"] == 3 and cfg["trainer"]["name"] == "cegis"
    assert ablation.config("paper_eq12", "polarnet", 0, "default") == {
        **synthesis.cell_config("paper_eq12", "polarnet", "cegis", 0), "figures": False}


@pytest.mark.parametrize("variants,match", [
    (["loss.decay_rate=-1"], "loss.decay_rate must be >= 0.0, got -1.0"),
    (["lower_bound"], "unknown variant 'lower_bound'; choose from default, lower_bound_0, lower_bound_0.1"),
    (["loop.itertions=3"], "unknown config key 'loop.itertions'. Did you mean 'loop.iterations'?"),
])
def test_ablation_rejects_a_lever_out_of_range_before_running(variants, match, tmp_path, capsys):
    assert ablation.main(["--out", str(tmp_path / "out"), "--variants", *variants]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_fit_fields_on_one_field(tmp_path):
    assert fit_fields.main(["--quick", "--out", str(tmp_path), "--steps", "20", "--vnets", "polarnet",
                            "--fields", "a_single_pole"]) == 0
    table = (tmp_path / "fit_table.md").read_text()
    assert "| a_single_pole | polarnet |" in table and "c_nine_minima" not in table
    assert (tmp_path / "fig3.png").is_file()


def test_simulate_certified_runs_the_cells_with_networks(capsys):
    """The committed paper_eq12 grid has one cell with its networks (the README's nlc.verify
    example): its certified set's sampled states all converge (slowly: none is within 1e-3 of
    the origin by 30 s, all are within 1e-2 by 120 s)."""
    from pathlib import Path
    from benchmarks import simulate_certified
    grid = Path(__file__).resolve().parents[1] / "benchmarks/results/grid/paper_eq12"
    argv = [str(grid), "--samples", "20", "--t-final", "120", "--dt", "0.05", "--tol", "1e-2"]
    assert simulate_certified.main(argv) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| `")]
    assert rows == ["| `paper_eq12__cegis__polarnet__s0` (paper_eq12/cells) | 0.1228 | 20 | uniform | 20 | 0 |"]


def test_simulate_certified_takes_a_run_and_a_level_given_apart(capsys, tmp_path):
    """``--run RUN_DIR LEVEL``: the committed card cell at its own level gives the folder's row
    (under the run's name), and bad input (a level that is not a number, a folder without
    networks, nothing to simulate) exits 2."""
    from pathlib import Path
    from benchmarks import simulate_certified
    cell = Path(__file__).resolve().parents[1] / "benchmarks/results/grid/paper_eq12/cells/paper_eq12__cegis__polarnet__s0"
    common = ["--samples", "20", "--t-final", "120", "--dt", "0.05", "--tol", "1e-2"]
    level = json.loads((cell / "summary.json").read_text())["certified_level"]
    assert simulate_certified.main(["--run", str(cell), repr(level), *common]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| `")]
    assert rows == ["| `paper_eq12__cegis__polarnet__s0` | 0.1228 | 20 | uniform | 20 | 0 |"]
    for argv in (["--run", str(cell), "high"], ["--run", str(tmp_path), "0.1"], []):
        with pytest.raises(SystemExit) as e:
            simulate_certified.main(argv)
        assert e.value.code == 2
    assert "--run" in capsys.readouterr().err


def test_verdicts_reads_a_committed_bundle(capsys):
    from benchmarks import verdicts
    from pathlib import Path
    grid = Path(__file__).resolve().parents[1] / "benchmarks/results/grid/paper_eq12"
    rows = {r["cell"]: r for r in verdicts.rows(grid)}
    card = rows["paper_eq12__cegis__polarnet__s0"]
    assert card["status"] == "certified" and card["verifier"] == "certified" and card["verifier stopped at"] == "-"
    assert card["first clean"] != "-" and card["first clean"] <= card["iterations"]
    assert float(card["domain fraction"]) > 0 and card["training + falsifier s"] > 0
    assert verdicts.main([str(grid)]) == 0
    assert "| paper_eq12__cegis__polarnet__s0 | certified |" in capsys.readouterr().out
    assert verdicts.main([str(grid / "nothing")]) == 2


def test_verify_throughput_prints_a_row_per_run(capsys):
    from benchmarks import verify_throughput
    from pathlib import Path
    card = str(Path(__file__).parents[1] / "benchmarks/results/grid/paper_eq12/cells/paper_eq12__cegis__polarnet__s0")
    # one certificate row per fill, with that fill's own box count and bound calls (a budget the
    # certificate completes in: under a tight one, a stopped top level's undecided boxes prove
    # the ladder's low rungs, which are then not searched, and the calls no longer tell the fills apart)
    assert verify_throughput.main([card, "--batches", "4", "16", "--reps", "1", "--max-boxes", "3000",
                                   "--fills", "0", "64"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and lines[0].count("|") == lines[2].count("|") == lines[3].count("|")
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    assert rows[0][0] == "paper_eq12__cegis__polarnet__s0" and rows[0][1] == "2"
    assert [r[4] for r in rows] == ["0", "64"]
    assert all(r[5] == "certified" and int(r[6].replace(",", "")) > 0 for r in rows)
    assert int(rows[0][-1]) > int(rows[1][-1])  # bisected once: more calls of the bound (21 and 12)


def test_bound_tightness_prints_a_row_per_run_and_a_sound_bound(capsys):
    """On the card's networks: the bound lies above every sample, proves what it says, and the
    figures match a direct evaluation (8 boxes, the card's state coordinates)."""
    from benchmarks import bound_tightness
    from pathlib import Path
    card = str(Path(__file__).parents[1] / "benchmarks/results/grid/paper_eq12/cells/paper_eq12__cegis__polarnet__s0")
    r = bound_tightness.tightness(card, 0.5, 0.05, 8, 200, "auto", "affine")
    assert r["encloses"] and not r["whitened"] and 0 <= r["proved"] <= r["negative"] <= 8 and r["excess"] >= 0
    assert bound_tightness.main([card, "--boxes", "8", "--samples", "200", "--radius", "0.5",
                                 "--half-width", "0.05"]) == 0
    row = capsys.readouterr().out.strip().splitlines()[2]
    assert row.startswith("| paper_eq12__cegis__polarnet__s0 | state | 0.5 | 0.05 |") and row.endswith("| yes |")
    assert f"| {r['proved']}/8 | {r['negative']}/8 |" in row
    assert bound_tightness.main([card + "-missing"]) == 2
    # --value: V's enclosure, at least as wide as the sampled range and holding every sample
    w = bound_tightness.tightness(card, 0.5, 0.05, 8, 200, "auto", "affine", value=True)
    assert w["encloses"] and w["width"] >= 1
    capsys.readouterr()
    assert bound_tightness.main([card, "--boxes", "8", "--samples", "200", "--value", "--relaxation", "crown"]) == 0
    row = capsys.readouterr().out.strip().splitlines()[2]
    assert row.startswith("| paper_eq12__cegis__polarnet__s0 | crown | state | 0.3 | 0.01 |") and row.endswith("| yes |")


def test_gpu_check_compares_devices_and_refuses_a_missing_one(capsys):
    """The GPU check's CPU side (a machine without a GPU runs the same code with ``--devices cpu
    cpu``): a row per run and device, bitwise equal bounds on equal devices; a device that is not
    there exits 3 with what to install."""
    from benchmarks import gpu_check
    assert gpu_check.main(["--devices", "cpu", "cpu", "--runs", "card", "--batches", "8", "32", "--reps", "1",
                           "--no-certify"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 5 and all(line.count("|") == lines[1].count("|") for line in lines[1:])
    cols = [c.strip() for c in lines[4].strip("|").split("|")]
    assert cols[:2] == ["card", "cpu"] and cols[4] == "0.0e+00"
    assert gpu_check.main(["--devices", "cpu", "--runs", "card", "--batches", "8", "--reps", "1", "--max-boxes", "100",
                           "--fills", "64"]) == 0
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in capsys.readouterr().out.strip().splitlines()[3:]]
    assert [r[1] for r in rows] == ["cpu, fill 64"] and rows[0][-4] in ("certified", "unknown")
    assert gpu_check.main(["--devices", "tpu"]) == 3
    assert "'cpu', 'cuda' or 'cuda:N'" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert gpu_check.main(["--devices", "cpu", "cuda"]) == 3
        assert "install a CUDA build of torch" in capsys.readouterr().err


def test_sublevel_hull_prints_a_row_per_level(tmp_path, capsys):
    # a saved 3-state PolarNet run: every level gets a verdict, the proved ones a hull inside the box
    import nlc.controllers as controllers
    import nlc.vnets as vnets
    import systems
    from benchmarks import sublevel_hull
    torch.manual_seed(0)
    v = vnets.make("polarnet", 3)
    u = controllers.make("linear", systems.make("rigid_body"), K=[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    (tmp_path / "config.json").write_text(json.dumps({"system": "rigid_body", "vnet": "polarnet", "controller": {
        "name": "linear", "params": {"K": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]}}}))
    torch.save(v.state_dict(), tmp_path / "vnet.pt")
    torch.save(u.state_dict(), tmp_path / "controller.pt")
    assert sublevel_hull.main([str(tmp_path), "--fractions", "4", "0.5", "--cells", "2000", "--samples", "2000",
                               "--faces"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and all(line.count("|") == lines[0].count("|") for line in lines)
    quarter, double = ([c.strip() for c in line.strip("|").split("|")] for line in lines[2:])
    assert quarter[3] == "proved" and 0 < float(quarter[6]) < 1 and quarter[7] in ("proved", "undecided")
    assert double[3] == "refuted" and double[6] == "-" and double[7] == "refuted"


@pytest.mark.parametrize("reason,short", [
    ("V's sound lower bound on the domain boundary is not positive (-1e-13): ...", "boundary bound"),
    ("V' < 0 could not be proved on any sublevel annulus tried (V > 0.00242 on the domain boundary not proved "
     "within 100000 boxes); budget spent: max_boxes", "boundary (budget)"),
    ("V' < 0 could not be proved on any sublevel annulus tried (a point of the domain boundary has V <= 0.1)",
     "boundary refuted"),
    ("V' < 0 could not be proved on any sublevel annulus tried (stopped by max_boxes with 5962 unproved boxes); "
     "budget spent: max_boxes", "decrease (budget)"),
    ("V' < 0 could not be proved on any sublevel annulus tried (a state outside the domain has V <= 0.07742)",
     "boundary refuted"),
])
def test_verdicts_names_where_the_verifier_stopped(reason, short):
    from benchmarks.verdicts import _stop
    assert _stop(reason) == short


def test_regions_table_reads_the_cells_and_counts_those_reaching_a_reference(tmp_path, capsys):
    from benchmarks import regions
    cells = [{"cell": "cells/b__s1", "summary": {"status": "unknown", "wall_time_s": 3.0, "certified_volume": None,
                                                 "simulated_roa_fraction": 0.5}},
             {"cell": "cells/a__s0", "summary": {"status": "certified", "wall_time_s": 12.4, "certified_volume": 30.0,
                                                 "certified_area_fraction": 0.3, "simulated_roa_fraction": 0.6,
                                                 "certificate": {"boxes": 12345}}}]
    (tmp_path / "cells.jsonl").write_text("\n".join(json.dumps(c) for c in cells) + "\n")
    assert regions.main([str(tmp_path), "--reference", "25"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[2] == "| a__s0 | certified | 30 | 0.3 | 0.600 | 0.50 | 12,345 | 12 |"
    assert out[3] == "| b__s1 | unknown | - | - | 0.500 | - | - | 3 |"
    assert out[-1] == "1 of 2 cells certify a volume >= 25."
    assert regions.main([str(tmp_path / "missing")]) == 2


@pytest.mark.parametrize("vnet", ["quadratic", "mlp"])
def test_regions_exact_volume_is_the_ellipsoids_and_only_for_a_quadratic_v(tmp_path, vnet):
    """``ellipsoid_volume`` of a saved cell: ``pi^2 / 2 c^2 / sqrt(det P)`` for ``x^T P x`` in 4
    states (P given, so the closed form is independent of the Hessian the code takes), against
    the share of 2,000,000 uniform samples; ``None`` for a V that is no quadratic form."""
    import math
    import numpy as np
    from benchmarks.regions import ellipsoid_volume
    from nlc.components import build
    from nlc.config import RunConfig

    P = np.diag([1 / 3.6 ** 2, 1 / 2.4 ** 2, 1 / 144, 1 / 144]) * 4
    params = {"P": P.tolist()} if vnet == "quadratic" else {}
    config = RunConfig.from_dict({"system": {"name": "cartpole", "params": {"domain": [3.6, 2.4, 12, 12]}},
                                  "vnet": {"name": vnet, "params": params},
                                  "controller": {"name": "linear", "params": {}}})
    system, v, u, _ = build(config)
    (tmp_path / "config.json").write_text(json.dumps(config.to_dict()))
    torch.save(v.state_dict(), tmp_path / "vnet.pt")
    torch.save(u.state_dict(), tmp_path / "controller.pt")
    got = ellipsoid_volume(tmp_path, 1.0)
    if vnet != "quadratic":
        assert got is None
        return
    closed = math.pi ** 2 / 2 / math.sqrt(np.linalg.det(P))
    assert got == pytest.approx(closed, rel=1e-5)  # P is stored in float32
    x = system.domain.sample(2_000_000, torch.Generator().manual_seed(0), dtype=torch.float64)
    with torch.no_grad():
        share = float((v.double()(x) <= 1.0).double().mean())
    assert share * system.domain.volume() == pytest.approx(got, rel=0.01)
    assert ellipsoid_volume(tmp_path, 4.1) is None  # that ellipsoid leaves the box


@pytest.mark.parametrize("vnet", ["polarnet", "quadratic"])
def test_regions_flow_volume_is_a_scaling_flows_ellipse_and_only_for_polarnet(tmp_path, vnet, capsys):
    """``flow_volume`` of a saved cell whose PolarNet is a diagonal scaling (every f_s a constant,
    every f_t 0): the ellipse ``pi c / (d1 d2)``; ``None`` for another V; and ``--exact``
    tabulates it in its own column, beside the same ellipse's closed form."""
    import math
    from benchmarks import regions
    from nlc.components import build
    from nlc.config import RunConfig
    from tests.networks import scaling_polarnet

    config = RunConfig.from_dict({"system": {"name": "paper_eq12"}, "vnet": {"name": vnet},
                                  "controller": {"name": "linear", "params": {}}})
    system, v, u, _ = build(config)
    if vnet == "polarnet":
        scaling_polarnet(2, [0.3, -0.2, 0.5, 0.1], v)
    cell = tmp_path / "grid" / "cell"
    cell.mkdir(parents=True)
    (cell / "config.json").write_text(json.dumps(config.to_dict()))
    torch.save(v.state_dict(), cell / "vnet.pt")
    torch.save(u.state_dict(), cell / "controller.pt")
    got = regions.flow_volume(cell, 0.05)
    if vnet != "polarnet":
        assert got is None
        return
    with torch.no_grad():
        d = v.double().psi(torch.eye(2, dtype=torch.float64)).diagonal()
    assert got == pytest.approx(math.pi * 0.05 / float(d.prod()), rel=1e-6)  # weights stored in float32
    summary = {"status": "certified", "certified_level": 0.05, "certified_volume": 0.2, "certified_area_fraction": 0.05,
               "simulated_roa_fraction": 0.5, "wall_time_s": 1.0, "certificate": {"boxes": 10}}
    (tmp_path / "grid" / "cells.jsonl").write_text(json.dumps({"cell": "cell", "summary": summary}) + "\n")
    assert regions.main([str(tmp_path / "grid"), "--exact"]) == 0
    out = capsys.readouterr().out
    # a scaling flow's V is a quadratic form too: both columns, computed two ways, agree
    assert "flow volume (PolarNet)" in out and f"| {got:.4g} | {got:.4g} |" in out


def test_fossil_problems_run_on_fossils_boxes_and_tabulate(tmp_path, capsys):
    from benchmarks import fossil
    assert fossil.main(["--problems", "nonpoly0", "--vnets", "quadratic", "--seeds", "0", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| `nonpoly0` | `quadratic` | 1/1 |" in out  # certified, as in every measured run
    rows = (tmp_path / "fossil_runs.csv").read_text().strip().splitlines()
    assert len(rows) == 2 and rows[1].startswith("nonpoly0,nonpoly0,quadratic,0,certified,")
    assert fossil.main(["--vnets", "polarnett", "--out", str(tmp_path)]) == 2
    assert "unknown V family 'polarnett'" in capsys.readouterr().err
    # the boxes are FOSSIL's balls' (radius 1, 3, 3, 10)
    import systems
    for problem, radius in [("nonpoly0", 1.0), ("poly2", 3.0), ("nonpoly2", 3.0), ("ctrllyap0", 10.0)]:
        name, params = fossil.PROBLEMS[problem]
        box = systems.make(name, **params).domain
        assert set(box.upper) == {radius} and set(box.lower) == {-radius}, problem


def test_simulate_certifieds_flow_states_lie_in_the_set():
    """Where uniform samples miss a small certified set, PolarNet's are drawn as ``Psi^{-1}`` of
    the ball: every state drawn has ``V <= level`` and lies in the domain, and they reach the
    set's edge (the largest V among them is near the level)."""
    import torch
    import nlc
    import systems
    from benchmarks.simulate_certified import _flow_states
    torch.manual_seed(0)
    system = systems.make("pvtol")
    v = nlc.vnets.make("polarnet", system.n_states).double()
    level = 1e-4
    x = _flow_states(system, v, level, 200, torch.Generator().manual_seed(1))
    with torch.no_grad():
        values = v(x)
    assert len(x) == 200 and bool(system.domain.contains(x).all())
    assert float(values.max()) <= level and float(values.max()) > 0.5 * level


def test_simulate_certifieds_flow_states_are_uniform_in_the_set():
    """The flow's states are kept with probability ``|det D Psi^{-1}|`` over the largest drawn,
    so they are uniform in the set: on a PolarNet whose determinant varies 100-fold over the
    set, their share in ``{V <= 0.3 c}`` is the flow's volume ratio (0.153), not the ball's
    0.3 that unweighted images of the ball give."""
    import math
    import torch
    import nlc
    import systems
    from benchmarks.simulate_certified import _flow_states
    from nlc.certificate import sublevel_fraction
    system = systems.make("paper_eq12")
    torch.manual_seed(3)
    v = nlc.vnets.make("polarnet", 2).double()
    for p in v.parameters():
        p.data += 0.5 * torch.randn_like(p)
    c = 0.9428941126138101  # its set spans |x1| <= 0.61, |x2| <= 0.05: inside the unit box
    want = sublevel_fraction(system, v, 0.3 * c, inside=True)[0] / sublevel_fraction(system, v, c, inside=True)[0]
    x = _flow_states(system, v, c, 2000, torch.Generator().manual_seed(1))
    with torch.no_grad():
        share = float((v(x) <= 0.3 * c).double().mean())
    assert len(x) == 2000 and 0.14 < want < 0.17
    assert share == pytest.approx(want, abs=4 * math.sqrt(want * (1 - want) / 2000))
