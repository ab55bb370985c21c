"""Bad mission and EPOS files: every one is refused with an error naming the file, the line and the
rule it breaks; every real M-SET input that is a sound mission still loads."""

from __future__ import annotations

import csv

import numpy as np
import pytest

import mset_env
from mset_env import MissionError, grid, load_mset_csv, load_pneuma
from mset_env.baselines.epos_io import (EposFileError, load_dataset, read_config, read_goal, read_plans,
                                        write_goal, write_plans)
from mset_env.bench import PRESETS
from mset_env.cli import main
from mset_env.missions import BASE_REACH_PITCHES, GRID_FIELDS, MIN_CELL_M, resolve_mission

HEADER = "type,id,x,y,z,value\n"


def mission_file(tmp_path, cells, bases=((-1.0, -1.0),), name="m.csv"):
    """A mission CSV: SENSE rows ``cells`` (x, y) from line 2, then BASE rows ``bases``."""
    rows = [f"SENSE,{i},{x},{y},1,{i + 1}" for i, (x, y) in enumerate(cells)]
    rows += [f"BASE,{i},{x},{y},0,0" for i, (x, y) in enumerate(bases)]
    path = tmp_path / name
    path.write_text(HEADER + "\n".join(rows) + "\n")
    return path


ROW = [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0)]


# ----------------------------------------------------------------------------- mission geometry


def test_the_drone_is_the_crazyflie_preset():
    assert MIN_CELL_M == 2 * mset_env.CRAZYFLIE_2_1.radius_m == 0.1


def test_one_cell_very_close_to_another_does_not_shrink_every_cell(tmp_path):
    path = mission_file(tmp_path, ROW + [(3.05, 1.0)])
    with pytest.raises(MissionError, match=r"m\.csv:6: cell 4 is 0\.05 m from cell 3 \(line 5\) along x, "
                                           r"so the inferred cell size 0\.05 x 1 m is smaller than a drone "
                                           r"\(0\.1 m\): cells must be at least a drone wide"):
        load_mset_csv(path)


def test_a_close_cell_wider_than_a_drone_breaks_the_even_spacing(tmp_path):
    path = mission_file(tmp_path, ROW + [(3.15, 1.0)])
    with pytest.raises(MissionError, match=r"m\.csv:3: cell centres are unevenly spaced along x: cell 1 is "
                                           r"1 m from cell 0 \(line 2\), but cell 4 \(line 6\) is 0\.15 m "
                                           r"from cell 3 \(line 5\); the cell size is inferred only when the "
                                           r"gaps agree within 5%"):
        load_mset_csv(path)


def test_irregular_spacing_needs_an_explicit_cell_size(tmp_path):
    cells = [(x, y) for x in (0.0, 0.3, 2.0, 4.0) for y in (0.0, 2.0, 4.0)]
    path = mission_file(tmp_path, cells)
    with pytest.raises(MissionError, match=r"m\.csv:\d+: cell centres are unevenly spaced along x: .*"
                                           r"pass cell_size for other layouts"):
        load_mset_csv(path)
    m = load_mset_csv(path, cell_size=0.25)
    assert m.cell_sizes[0].tolist() == [0.25, 0.25] and m.n_cells == 12


def test_evenly_spaced_centres_within_the_tolerance_load(tmp_path):
    # coordinates rounded to two decimals: gaps of 0.33 and 0.34 m agree within 5 %
    path = mission_file(tmp_path, [(0.0, 0.0), (0.33, 0.0), (0.67, 0.0), (1.0, 0.0)])
    assert load_mset_csv(path).cell_sizes[0] == pytest.approx([0.33, 0.33])
    path = mission_file(tmp_path, [(0.0, 0.0), (0.33, 0.0), (0.7, 0.0), (1.0, 0.0)])
    with pytest.raises(MissionError, match="unevenly spaced along x"):
        load_mset_csv(path)


def test_a_missing_column_breaks_the_even_spacing(tmp_path):
    path = mission_file(tmp_path, [(0.0, 0.0), (1.0, 0.0), (3.0, 0.0)])
    with pytest.raises(MissionError, match=r"m\.csv:4: cell centres are unevenly spaced along x: cell 2 is "
                                           r"2 m from cell 1 \(line 3\)"):
        load_mset_csv(path)
    assert load_mset_csv(path, cell_size=1.0).n_cells == 3


SCATTERED = [(0.0, 0.1), (2.1, 0.0), (4.0, 0.2), (1.0, 1.9), (3.05, 2.1), (0.2, 4.0), (2.2, 3.9)]


def test_scattered_points_get_square_cells_from_their_closest_pair(tmp_path):
    m = load_mset_csv(mission_file(tmp_path, SCATTERED))
    pts = np.asarray(SCATTERED)
    d = np.hypot(*(pts[:, None] - pts[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert m.cell_sizes[0] == pytest.approx([d.min() / np.sqrt(2)] * 2)


def test_one_scattered_point_squeezed_next_to_another_is_refused(tmp_path):
    path = mission_file(tmp_path, SCATTERED + [(4.1, 0.5)], bases=[(-0.4, -0.4)])
    with pytest.raises(MissionError, match=r"m\.csv:9: cell 7 is 0\.316\d* m from cell 2 \(line 4\), under 0\.5 x "
                                           r"the median nearest-neighbour distance .* pass cell_size"):
        load_mset_csv(path)
    assert load_mset_csv(path, cell_size=0.2).n_cells == 8


def test_a_lattice_finer_than_a_drone_is_refused(tmp_path):
    cells = [(0.05 * i, 0.05 * j) for i in range(3) for j in range(3)]
    path = mission_file(tmp_path, cells, bases=[(-0.1, -0.1)])
    with pytest.raises(MissionError, match=r"m\.csv:\d+: cell \d is 0\.05 m from cell \d \(line \d\) along x, "
                                           r"so the inferred cell size 0\.05 x 0\.05 m is smaller than a drone"):
        load_mset_csv(path)


def test_an_explicit_cell_size_below_a_drone_is_refused(tmp_path):
    path = mission_file(tmp_path, ROW)
    with pytest.raises(MissionError, match=r"m\.csv: cells are 0\.05 x 0\.05 m, smaller than a drone \(0\.1 m\); "
                                           r"cells must be at least a drone wide"):
        load_mset_csv(path, cell_size=0.05)
    assert load_mset_csv(path, cell_size=MIN_CELL_M).cell_sizes[0].tolist() == [0.1, 0.1]


def test_a_far_base_does_not_stretch_the_arena(tmp_path):
    path = mission_file(tmp_path, ROW, bases=[(-1.0, -1.0), (100.0, 0.0)])
    with pytest.raises(MissionError, match=r"m\.csv:7: base 1 at \(100, 0\) is 96\.5 m beyond the cells along x, "
                                           r"96\.5 pitches of 1 m; bases must lie within 3 pitches of the cells"):
        load_mset_csv(path)


@pytest.mark.parametrize("pitches, loads", [(BASE_REACH_PITCHES, True), (BASE_REACH_PITCHES + 0.01, False)])
def test_bases_may_lie_up_to_three_pitches_from_the_cells(tmp_path, pitches, loads):
    # the cells' rectangle ends at y = 0.5; a base `pitches` pitches (1 m each) above it
    path = mission_file(tmp_path, ROW, bases=[(1.5, 0.5 + pitches)])
    if loads:
        assert load_mset_csv(path).arena[3] == pytest.approx(0.75 + pitches)
    else:
        with pytest.raises(MissionError, match=r"m\.csv:6: base 0 .* along y, 3\.01 pitches of 1 m"):
            load_mset_csv(path)


def test_a_base_is_measured_in_pitches_not_in_small_cells(tmp_path):
    cells = [(float(x), float(y)) for x in (1, 2, 3) for y in (1, 2, 3)]
    path = mission_file(tmp_path, cells, bases=[(0.0, 0.0), (4.0, 4.0)])
    assert load_mset_csv(path, cell_size=0.2).n_bases == 2  # 0.9 m away: 0.9 pitches of 1 m


def test_bad_margin_is_refused(tmp_path):
    path = mission_file(tmp_path, ROW)
    with pytest.raises(MissionError, match=r"m\.csv: margin_m -1 must be a finite distance >= 0"):
        load_mset_csv(path, margin_m=-1)


@pytest.mark.parametrize("field", GRID_FIELDS)
def test_generated_grids_and_the_testbed_obey_the_rules(field):
    for rows, cols, size in ((1, 1, 0.5), (1, 7, MIN_CELL_M), (5, 5, 0.5), (10, 10, 1.0)):
        m = grid(rows, cols, field, cell_size_m=size, n_bases=12)
        assert m.n_cells == rows * cols and np.all(m.cell_sizes == size)
    assert mset_env.testbed(seed=3).n_cells == 6


def test_benchmark_presets_build():
    names = {name for config in PRESETS.values() for name in config.missions}
    for name in names:
        assert resolve_mission(name, seed=0).n_cells > 0


def test_generated_grids_refuse_bad_geometry():
    with pytest.raises(MissionError, match=r"^grid2x2-random-s0: cells are 0\.05 x 0\.05 m, smaller than a drone"):
        grid(2, 2, cell_size_m=0.05)
    with pytest.raises(MissionError, match=r"^grid2x2-random-s0: base 0 at \(-3, -3\) is 2\.5 m beyond the "
                                           r"cells along x, 5 pitches of 0\.5 m; bases must lie within 3 pitches"):
        grid(2, 2, border_m=5.0)


# ----------------------------------------------------------------------------- pNEUMA files

PNEUMA_HEADER = "track_id; type; traveled_d; avg_speed; lat; lon; speed; lon_acc; lat_acc; time\n"
PNEUMA_LINE = "1; Car; 100.0; 20.0; 37.9800; 23.7300; 10.0; 0.1; 0.0; 0.0; 37.9810; 23.7310; 10.0; 0.1; 0.0; 1.0;\n"


def test_a_pneuma_grid_of_cells_smaller_than_a_drone_names_the_file(tmp_path):
    path = tmp_path / "pneuma.csv"
    path.write_text(PNEUMA_HEADER + PNEUMA_LINE)
    with pytest.raises(MissionError, match=r"pneuma\.csv: cells are 0\.01 x 0\.01 m, smaller than a drone"):
        load_pneuma(path, 2, 2, cell_size_m=0.01)
    tiny = (37.98, 23.73, 37.98 + 1e-9, 23.73 + 1e-9)  # a millimetre-sized area at real scale
    with pytest.raises(MissionError, match=r"pneuma\.csv: cells are .* smaller than a drone"):
        load_pneuma(path, 2, 2, area=tiny)
    assert load_pneuma(path, 2, 2).n_cells == 4


@pytest.mark.parametrize("line, pattern", [
    (b"\xff\xfe\x00garbage; \x81\n", r"pneuma\.csv:2: not UTF-8 text"),
    (b"inf; Car; 1.0; 2.0; 37.98; 23.73; 1.0; 0; 0; 0.0\n", r"pneuma\.csv:2: track_id 'inf' is not finite"),
    (b"nan; Car; 1.0; 2.0; 37.98; 23.73; 1.0; 0; 0; 0.0\n", r"pneuma\.csv:2: track_id 'nan' is not finite"),
    (b"1.5; Car; 1.0; 2.0; 37.98; 23.73; 1.0; 0; 0; 0.0\n", r"pneuma\.csv:2: track_id '1\.5' is not an integer"),
])
def test_garbled_pneuma_lines_are_named(tmp_path, line, pattern):
    path = tmp_path / "pneuma.csv"
    path.write_bytes(PNEUMA_HEADER.encode() + line)
    with pytest.raises(MissionError, match=pattern):
        load_pneuma(path, 2, 2)


# ----------------------------------------------------------------------------- the real files


def _sense_rows(path) -> int:
    with path.open() as handle:
        return sum(1 for row in csv.reader(handle) if row and row[0].strip() == "SENSE")


def test_every_real_mission_file_loads_or_is_refused_for_a_stated_reason(mset_ref):
    files = sorted(mset_ref.glob("*.csv"))
    assert {f.name for f in files} >= {"testbed.csv", "pneuma_grid.csv", "10x10_random.csv", "pneuma_points.csv"}
    for path in files:
        if path.name == "10x10_random.csv":  # empty upstream
            with pytest.raises(MissionError, match=r"10x10_random\.csv: the file is empty"):
                load_mset_csv(path)
            continue
        m = load_mset_csv(path)
        if path.name == "pneuma_points.csv":
            # ten scattered area centres: square cells from the closest pair (217.1 m apart)
            np.testing.assert_allclose(m.cell_sizes, 217.1 / np.sqrt(2), rtol=1e-3)
        assert m.n_cells == _sense_rows(path) and m.n_bases == 4, path.name
        assert np.all(m.cell_sizes >= MIN_CELL_M), path.name
        xmin, ymin, xmax, ymax = m.arena
        span = np.array([xmax - xmin, ymax - ymin])
        cells = m.cell_bounds()
        cells_span = cells[:, 2:].max(axis=0) - cells[:, :2].min(axis=0)
        # the walls enclose the cells with at most the bases' reach (plus the default margins) around them
        assert np.all(span <= cells_span + 2 * (BASE_REACH_PITCHES + 1) * m.cell_sizes.max(axis=0) + 0.5), path.name


def test_real_grid_files_keep_their_geometry(mset_ref):
    m = load_mset_csv(mset_ref / "testbed.csv")
    assert m.cell_sizes[0].tolist() == [0.5533, 0.47] and m.arena == pytest.approx((-1.1066, -0.72, 1.1066, 0.72))
    m = load_mset_csv(mset_ref / "3x3_gaussian.csv")
    assert m.cell_sizes[0].tolist() == [1.0, 1.0] and m.arena == (-0.25, -0.25, 4.25, 4.25)
    m = load_mset_csv(mset_ref / "pneuma_grid_Car.csv")
    assert m.n_cells == 411 and m.cell_sizes[0] == pytest.approx([55.1629078, 65.1517867])


# ----------------------------------------------------------------------------- EPOS files


def epos_case(tmp_path, props: str, agents: int = 3, plans: int = 4, dim: int = 3):
    """An ``epos.properties`` (the given lines) with a dataset ``mine`` of random plans and a goal."""
    rng = np.random.default_rng(0)
    data = tmp_path / "datasets" / "mine"
    data.mkdir(parents=True, exist_ok=True)
    for i in range(agents):
        write_plans(data / f"agent_{i}.plans", rng.random((plans, dim)), rng.random(plans))
    write_goal(data / "goal.target", np.arange(1.0, dim + 1))
    conf = tmp_path / "epos.properties"
    conf.write_text("# a comment\ndataset=mine\n" + props)
    return conf, data


@pytest.mark.parametrize("key", ["numAgents", "numPlans", "planDim", "numIterations", "numSimulations",
                                 "numChildren"])
@pytest.mark.parametrize("value", ["-3", "0", "2.5", "abc", "", "1e3"])
def test_counts_must_be_integers_of_at_least_one(tmp_path, key, value):
    conf, _ = epos_case(tmp_path, f"numIterations=5\n{key} = {value}\n")
    pattern = rf"epos\.properties:4: {key} = '{value}' must be an integer >= 1"
    with pytest.raises(EposFileError, match=pattern):
        read_config(conf)


@pytest.mark.parametrize("props, message", [
    ("numChildren=1001\n", "numChildren = 1001 is above the largest supported, 1000"),
    ("numIterations=100001\n", "numIterations = 100001 is above the largest supported, 100000"),
    ("numSimulations=2147483647\n", "numSimulations = 2147483647 is above the largest supported, 10000"),
    ("numSimulations=10000\nnumIterations=10000\n", "numSimulations x numIterations = 100000000 is above 10000000"),
    ("shuffle=10001\n", "shuffle = 10001 is above the largest supported, 10000"),
    # beyond Java's int, which Integer.parseInt refuses
    ("numChildren=2147483648\n", r"numChildren = '2147483648' must be an integer >= 1, as the Java tool reads it "
                                 r"\(Integer\.parseInt, .* to 2147483647\)"),
    ("shuffle=100000000000000000000\n", r"shuffle = '100000000000000000000' must be an integer >= 0, as the Java"),
])
def test_counts_too_large_to_finish_are_refused(tmp_path, props, message):
    conf, _ = epos_case(tmp_path, "numAgents=3\n" + props)
    with pytest.raises(EposFileError, match=r"epos\.properties:\d+: " + message):
        read_config(conf)


def test_a_negative_num_plans_does_not_drop_plans_through_the_cli(tmp_path, capsys):
    conf, _ = epos_case(tmp_path, "numPlans=-1\n")
    assert main(["epos", str(conf)]) == 2
    err = capsys.readouterr().err
    assert "epos.properties:3: numPlans = '-1' must be an integer >= 1" in err and "Traceback" not in err
    conf, _ = epos_case(tmp_path, "numPlans=2\nnumAgents=+2\n")
    plans, _, _ = load_dataset(read_config(conf))
    assert plans.shape == (2, 2, 3)


@pytest.mark.parametrize("props, pattern", [
    ("weightsString = \"0.8,0.5\"\n", r"epos\.properties:3: weightsString '0\.8,0\.5' needs 0 <= alpha, beta "
                                      r"and alpha \+ beta <= 1"),
    ("weightsString = \"NaN,0\"\n", r"epos\.properties:3: weightsString 'NaN,0' needs"),
    ("weightsString = \"nan,0\"\n", r"epos\.properties:3: weightsString 'nan,0': alpha 'nan' is not a number as "
                                     r"the Java tool reads it \(Double\.parseDouble"),
    ("weightsString = 0.1\n", r"epos\.properties:3: weightsString '0\.1' must be 'alpha,beta'"),
    ("globalCostFunction=MAGIC\n", r"epos\.properties:3: unknown globalCostFunction 'MAGIC' \(VAR, RSS"),
    ("scaling=LOG\n", r"epos\.properties:3: unknown scaling 'LOG'"),
    ("localCostFunction=CHEAP\n", r"epos\.properties:3: unknown localCostFunction 'CHEAP'"),
])
def test_bad_settings_name_their_line(tmp_path, props, pattern):
    conf, _ = epos_case(tmp_path, props)
    with pytest.raises(EposFileError, match=pattern):
        read_config(conf)


def test_a_missing_dataset_folder_names_the_dataset_line(tmp_path):
    conf = tmp_path / "epos.properties"
    conf.write_text("numAgents=2\ndataset=nowhere\n")
    with pytest.raises(EposFileError, match=r"epos\.properties:2: dataset folder not found \(looked in .*nowhere"):
        read_config(conf)
    (tmp_path / "datasets" / "nowhere").mkdir(parents=True)
    with pytest.raises(EposFileError, match=r"nowhere: no agent_<i>\.plans file"):
        read_config(conf)


def test_a_binary_properties_file_is_named(tmp_path):
    conf = tmp_path / "epos.properties"
    conf.write_bytes(b"dataset=mine\n\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(EposFileError, match=r"epos\.properties:2: not UTF-8 text \(byte 0x89\)"):
        read_config(conf)


def test_a_binary_plan_file_is_named_with_its_line(tmp_path, capsys):
    conf, data = epos_case(tmp_path, "numIterations=3\n")
    (data / "agent_1.plans").write_bytes(b"0.5:1,2,3\n\xff\xd8\xff\xe0 JFIF\x00\x01\n")
    with pytest.raises(EposFileError, match=r"agent_1\.plans:2: not UTF-8 text \(byte 0xff\); is it a binary file\?"):
        read_plans(data / "agent_1.plans")
    assert main(["epos", str(conf)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mset epos: ") and "agent_1.plans:2: not UTF-8 text" in err and "Traceback" not in err


@pytest.mark.parametrize("text, pattern", [
    ("0.5:\n", r"agent_0\.plans:1: no values after the score"),
    ("0.5:1,2,3\nabc:1,2,3\n", r"agent_0\.plans:2: the score 'abc' is not a number as the Java tool reads plans "
                              r"\(Scanner\.nextDouble"),
    ("0.5:1,,3\n", r"agent_0\.plans:1: value 2 '' is not a number"),
    ("0.5:1,2:3\n", r"agent_0\.plans:1: value 2 '2:3' is not a number"),
    ("\x00\x00\x00\x00\n", r"agent_0\.plans:1: expected 'score:v1,v2,\.\.\.'"),
    ("0.5:1,2,3\n0.5:1,Infinity,3\n", r"agent_0\.plans:2: value 2 'Infinity' is not finite \(the Java tool reads it "
                                      r"as Infinity\); I-EPOS needs finite numbers"),
    ("0.5:1,2,3\n0.5:1,1e400,3\n", r"agent_0\.plans:2: value 2 '1e400' is not finite"),
    ("0.5:1,2,3\n0.5:1,inf,3\n", r"agent_0\.plans:2: value 2 'inf' is not a number"),
    ("", r"agent_0\.plans: no plan in the file"),
])
def test_garbled_plan_files_are_named_with_their_line(tmp_path, text, pattern):
    path = tmp_path / "agent_0.plans"
    path.write_text(text)
    with pytest.raises(EposFileError, match=pattern):
        read_plans(path)


def test_agents_with_other_plan_counts_or_dimensions_are_named(tmp_path):
    conf, data = epos_case(tmp_path, "")
    write_plans(data / "agent_2.plans", np.ones((3, 3)))
    with pytest.raises(EposFileError, match=r"agent_2\.plans: 3 plans of 3 values, but agent_0\.plans has 4 of 3"):
        load_dataset(read_config(conf))
    write_plans(data / "agent_2.plans", np.ones((4, 5)))
    with pytest.raises(EposFileError, match=r"agent_2\.plans: 4 plans of 5 values, but agent_0\.plans has 4 of 3"):
        load_dataset(read_config(conf))


@pytest.mark.parametrize("content, pattern", [
    (b"1.0,2.0\n", r"goal\.target: 2 values, but the plans have 3 dimensions"),
    (b"\n\n1.0,x,3.0\n", r"goal\.target:3: value 2 'x' is not a number as the Java tool reads goals "
                       r"\(Double\.parseDouble"),
    (b"1.0,NaN,3.0\n", r"goal\.target:1: value 2 'NaN' is not finite \(the Java tool reads it as NaN\)"),
    (b"1.0,nan,3.0\n", r"goal\.target:1: value 2 'nan' is not a number"),
    (b"1.0,\xe9,3.0\n", r"goal\.target:1: not UTF-8 text \(byte 0xe9\)"),
    (b"  \n", r"goal\.target: the goal file is empty"),
])
def test_bad_goal_files_are_named(tmp_path, content, pattern):
    conf, data = epos_case(tmp_path, "globalCostFunction=RSS\n")
    (data / "goal.target").write_bytes(content)
    with pytest.raises(EposFileError, match=pattern):
        load_dataset(read_config(conf))


def test_read_goal_skips_leading_blank_lines(tmp_path):
    path = tmp_path / "goal.target"
    path.write_text("\n1.5,2.5\n")
    assert read_goal(path).tolist() == [1.5, 2.5]


@pytest.mark.parametrize("rows, message", [
    (["SENSE,٠,0,0,1,1", "SENSE,1,1,0,1,1"], r"m\.csv:2: id '٠' is not a number"),
    (["SENSE,0,1_000,0,1,1", "SENSE,1,1,0,1,1"], r"m\.csv:2: x '1_000' is not a number"),
    (["SENSE,0,1e308,0,1,1", "SENSE,1,1.5e308,0,1,1"], r"m\.csv:2: cell 0 at \(1e\+308, 0\) lies beyond 1e\+06 m"),
    (["SENSE,0,0,0,1,1e308", "SENSE,1,1,0,1,1"], r"m\.csv:2: value 1e\+308 of cell 0 is above 1e\+09"),
    (["SENSE,0,0,0,1,0", "SENSE,1,1,0,1,0"], r"m\.csv: every requirement is 0: the mission has nothing to sense"),
    (["SENSE,0,0,0,1,1", "SENSE,1,100,0,1,1", "SENSE,2,0,0.1,1,1", "SENSE,3,100,0.1,1,1"],
     r"m\.csv: the inferred cells would be 100 x 0\.1 m, more than 10 times longer than wide; pass cell_size"),
])
def test_values_a_mission_cannot_mean_are_refused(tmp_path, rows, message):
    path = tmp_path / "m.csv"
    path.write_text(HEADER + "\n".join(rows + ["BASE,0,-1,0,0,0"]) + "\n")
    with pytest.raises(MissionError, match=message):
        load_mset_csv(path)


def test_a_repeated_header_column_and_oversized_maps_are_refused(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("type,type,id,x,y,value\nSENSE,BASE,0,0,0,1\n")
    with pytest.raises(MissionError, match=r"m\.csv:1: column 'type' appears 2 times in the header"):
        load_mset_csv(path)
    with pytest.raises(MissionError, match="grid: 1000x1000 is 1000000 cells, more than the 100000"):
        resolve_mission("grid1000x1000")
    with pytest.raises(MissionError, match="unknown mission 'grid²x²'"):
        resolve_mission("grid²x²")


# ----------------------------------------------------------------------------- numbers as the Java tool reads them

# Each spelling with what the Java tool (OpenJDK 17) reads from it, or None where it throws.
GOAL_SPELLINGS = [("0x1p3", 8.0), ("0x1P-2", 0.25), ("0x.8p1", 1.0), ("1d", 1.0), ("1.5e3F", 1500.0), (" 2.5 ", 2.5),
                  ("\ufeff3", 3.0), ("+.5", 0.5), ("1_000", None), ("١", None), ("１", None), ("inf", None),
                  ("nan", None), ("0x1", None), ("1e", None), ("NaNd", None), ("1 2", None)]
PLAN_SPELLINGS = [("١", 1.0), ("１", 1.0), ("٣e١", 30.0), ("0x1.0p3", 8.0), ("5.", 5.0), ("-.5", -0.5),
                  ("0x1p3", None), ("0x.8", None), ("1d", None), ("1_000", None), ("nan", None), ("∞", None),
                  (" 1", None), ("𝟏", None)]


def _read_goal_value(tmp_path, text):
    path = tmp_path / "goal.target"
    path.write_text(f"1,{text},3\n", encoding="utf-8")
    return read_goal(path)


@pytest.mark.parametrize("text, java", GOAL_SPELLINGS)
def test_goal_values_are_read_as_javas_double_parse_double(tmp_path, text, java):
    if java is None:
        with pytest.raises(EposFileError, match=r"goal\.target:1: value 2 .* is not a number as the Java tool reads "
                                                r"goals \(Double\.parseDouble"):
            _read_goal_value(tmp_path, text)
    else:
        assert _read_goal_value(tmp_path, text).tolist() == [1.0, java, 3.0]


@pytest.mark.parametrize("text, java", PLAN_SPELLINGS)
def test_plan_values_are_read_as_javas_scanner(tmp_path, text, java):
    path = tmp_path / "agent_0.plans"
    path.write_text(f"0.5:1,2\n0.25:1,{text}\n", encoding="utf-8")
    if java is None:
        with pytest.raises(EposFileError, match=r"agent_0\.plans:2: value 2 .* is not a number as the Java tool reads "
                                                r"plans \(Scanner\.nextDouble"):
            read_plans(path)
    else:
        assert read_plans(path)[0][1].tolist() == [1.0, java]


def test_plan_scores_may_group_thousands_and_trailing_commas_end_the_values(tmp_path):
    path = tmp_path / "agent_0.plans"
    path.write_text("1,000.5:1,2,\n٢:3,4\n", encoding="utf-8")
    vectors, scores = read_plans(path)
    assert scores.tolist() == [1000.5, 2.0] and vectors.tolist() == [[1.0, 2.0], [3.0, 4.0]]
    path.write_text("12,34:1,2\n")
    with pytest.raises(EposFileError, match=r"agent_0\.plans:1: the score '12,34' is not a number"):
        read_plans(path)


@pytest.mark.parametrize("value, java", [("１６", 16), ("+3", 3), ("\ufeff4", 4), ('"5"', 5), ("1 2", 12),
                                         ("1_0", None), ("0x10", None), ("2147483648", None), ("5.0", None)])
def test_counts_are_read_as_javas_integer_parse_int(tmp_path, value, java):
    conf, _ = epos_case(tmp_path, f"numIterations={value}\n")
    if java is None:
        with pytest.raises(EposFileError, match=r"epos\.properties:3: numIterations = .* must be an integer >= 1, as "
                                                r"the Java tool reads it \(Integer\.parseInt"):
            read_config(conf)
    else:
        assert read_config(conf).num_iterations == java


@pytest.mark.parametrize("weights, java", [("0x1p-2,0.25d", (0.25, 0.25)), ("\"0.1, 0.2\"", (0.1, 0.2)),
                                           ("0.3,0.4,", (0.3, 0.4)), ("1_0,0", None), ("٠,0", None)])
def test_weights_are_read_as_javas_double_parse_double(tmp_path, weights, java):
    conf, _ = epos_case(tmp_path, f"weightsString={weights}\n")
    if java is None:
        with pytest.raises(EposFileError, match=r"epos\.properties:3: weightsString .*: alpha .* is not a number as "
                                                r"the Java tool reads it \(Double\.parseDouble"):
            read_config(conf)
    else:
        cfg = read_config(conf)
        assert (cfg.alpha, cfg.beta) == java


def test_java_spellings_through_mset_epos(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    conf, data = epos_case(tmp_path, "globalCostFunction=RSS\nnumIterations=２\n")
    (data / "goal.target").write_text("0x1p0,2d,3\n")
    assert main(["epos", str(conf), "--out", "a"]) == 0
    assert (tmp_path / "a" / "global-response.csv").read_text().splitlines()[1] == "-1,-1,1.0,2.0,3.0"
    (data / "goal.target").write_text("1,2_0,3\n")
    assert main(["epos", str(conf), "--out", "b"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "goal.target:1: value 2 '2_0' is not a number as the Java tool reads goals" in err
