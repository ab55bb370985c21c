"""Missions: built in, generated, loaded, and every bad input named (SPEC 3.1)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

import mset_env
from mset_env import Mission, MissionError, grid, load_mset_csv, load_pneuma
from mset_env.missions import testbed as make_testbed
from mset_env.missions import GRID_FIELDS, pneuma_counts, resolve_mission


def test_testbed_is_the_labs_screen():
    m = make_testbed()
    assert m.n_cells == 6 and m.n_bases == 4
    assert m.requirements.tolist() == [5, 9, 4, 5, 4, 8]
    assert np.allclose(m.cell_sizes, [0.5533, 0.47])
    assert np.allclose(sorted(set(m.cell_centres[:, 0])), [-0.5533, 0.0, 0.5533])
    assert np.allclose(np.abs(m.bases), [0.8299, 0.47])
    xmin, ymin, xmax, ymax = m.arena
    assert xmin < -0.8299 and xmax > 0.8299 and ymin < -0.47 and ymax > 0.47


def test_testbed_seeded_maps_are_reproducible_integers_in_range():
    maps = [make_testbed(seed=s).requirements for s in range(40)]
    assert all(np.array_equal(r, make_testbed(seed=s).requirements) for s, r in enumerate(maps))
    assert len({tuple(r) for r in maps}) == 40
    flat = np.concatenate(maps)
    assert flat.min() >= 1 and flat.max() <= 10 and np.all(flat == np.round(flat))


def test_testbed_matches_msets_file(mset_ref):
    loaded = load_mset_csv(mset_ref / "testbed.csv")
    built = make_testbed()
    assert np.allclose(loaded.cell_centres, built.cell_centres)
    assert np.allclose(loaded.cell_sizes, built.cell_sizes)
    assert np.array_equal(loaded.requirements, built.requirements)
    assert np.allclose(loaded.bases, built.bases)


@pytest.mark.parametrize("field", GRID_FIELDS)
def test_generated_grids_are_seeded(field):
    a, b, c = grid(5, 4, field, seed=1), grid(5, 4, field, seed=1), grid(5, 4, field, seed=2)
    assert a.n_cells == 20 and np.array_equal(a.requirements, b.requirements)
    if field != "regular":
        assert not np.array_equal(a.requirements, c.requirements)
    assert np.all(a.requirements >= 0)
    # bases on the border ring, outside the cells, inside the walls
    lo, hi = a.cell_bounds()[:, :2].min(0), a.cell_bounds()[:, 2:].max(0)
    outside = np.any((a.bases < lo) | (a.bases > hi), axis=1)
    assert outside.all()


def test_grid_with_more_bases_spreads_them_on_the_border():
    m = grid(10, 10, "traffic", n_bases=12)
    assert m.n_bases == 12 and len(np.unique(np.round(m.bases, 9), axis=0)) == 12


def test_loads_msets_files(mset_ref):
    for name in ("3x3_gaussian.csv", "3x3_random.csv", "pneuma_grid.csv", "pneuma_grid_Car.csv"):
        m = load_mset_csv(mset_ref / name)
        assert m.n_cells > 0 and m.n_bases == 4
    m = load_mset_csv(mset_ref / "3x3_random.csv")
    assert m.requirements.tolist() == [9, 2, 10, 3, 4, 9, 9, 4, 7]
    assert np.allclose(m.cell_sizes, 1.0)
    big = load_mset_csv(mset_ref / "pneuma_grid.csv")
    assert big.n_cells == 422
    assert big.cell_sizes[0] == pytest.approx([55.222167, 65.151787], rel=1e-5)


def test_real_empty_file_gives_a_clear_error(mset_ref):
    with pytest.raises(MissionError, match=r"10x10_random\.csv: the file is empty"):
        load_mset_csv(mset_ref / "10x10_random.csv")


def write(tmp_path, text, name="m.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


HEADER = "type,id,x,y,z,value\n"
GOOD = HEADER + "SENSE,0,0,0,1,5\nSENSE,1,1,0,1,3\nBASE,0,-1,-1,0,0\n"


@pytest.mark.parametrize("text, pattern", [
    ("", r"m\.csv: the file is empty"),
    ("\n  \n", r"m\.csv: the file is empty"),
    ("type,id,x,y,z\nSENSE,0,0,0,1\n", r"m\.csv:1: missing column\(s\) value"),
    ("kind,id,x,y,z,value\n", r"m\.csv:1: missing column\(s\) type"),
    (HEADER + "SENSE,0,0,0,1,abc\n", r"m\.csv:2: value 'abc' is not a number"),
    (HEADER + "SENSE,0,0,zero,1,4\n", r"m\.csv:2: y 'zero' is not a number"),
    (HEADER + "SENSE,0,0,0,1,-2\nBASE,0,1,1,0,0\n", r"m\.csv:2: value -2 is negative"),
    (HEADER + "SENSE,0,0,0,1,nan\n", r"m\.csv:2: value 'nan' is not finite"),
    (HEADER + "SENSE,0,0,0,1,inf\n", r"m\.csv:2: value 'inf' is not finite"),
    (HEADER + "SENSE,0,0,0,1,1\nSENSE,0,1,0,1,1\nBASE,0,2,2,0,0\n", r"m\.csv:3: duplicate cell id 0 \(first on line 2\)"),
    (HEADER + "SENSE,0,0,0,1,1\nBASE,0,2,2,0,0\nBASE,0,3,3,0,0\n", r"m\.csv:4: duplicate base id 0"),
    (HEADER + "BASE,0,2,2,0,0\n", r"m\.csv: no cell \(no SENSE row\)"),
    (HEADER + "SENSE,0,0,0,1,1\nSENSE,1,1,0,1,1\n", r"m\.csv: no base \(no BASE row\)"),
    (HEADER + "SENSE,0,0,0,1,1\nSENSE,1,0.5,0,1,1\nSENSE,2,1.0,0,1,1\nSENSE,3,1.25,0,1,1\nBASE,0,-1,-1,0,0\n",
     r"m\.csv:3: cell centres are unevenly spaced along x: cell 1 is 0\.5 m from cell 0 \(line 2\), "
     r"but cell 3 \(line 5\) is 0\.25 m from cell 2 \(line 4\)"),
    (HEADER + "SENSE,0,0,0,1,1\nSENSE,1,0,0,1,2\nBASE,0,-1,-1,0,0\n", r"m\.csv:3: cell 1 overlaps cell 0"),
    (HEADER + "SENSE,0,0,0,1,1\nBASE,0,-1,-1,0,0\n", r"m\.csv: cannot infer the cell size from a single cell"),
    (HEADER + "SENSE,0,0,0\n", r"m\.csv:2: 4 fields, expected 6"),
    (HEADER + "SENSE,0.5,0,0,1,1\n", r"m\.csv:2: id '0\.5' is not an integer"),
    (HEADER + "CELL,0,0,0,1,1\n", r"m\.csv:2: unknown type 'CELL'"),
])
def test_bad_mission_files_name_file_line_and_problem(tmp_path, text, pattern):
    path = write(tmp_path, text)
    with pytest.raises(MissionError, match=pattern):
        load_mset_csv(path)


def test_explicit_cell_size_that_overlaps_is_refused(tmp_path):
    path = write(tmp_path, GOOD)
    assert load_mset_csv(path).cell_sizes[0].tolist() == [1.0, 1.0]
    with pytest.raises(MissionError, match=r"m\.csv:3: cell 1 overlaps cell 0"):
        load_mset_csv(path, cell_size=1.5)
    with pytest.raises(MissionError, match="cell_size"):
        load_mset_csv(path, cell_size=-1)


def test_leading_spaces_and_missing_file(tmp_path):
    path = write(tmp_path, "type, id, x, y, z, value\nSENSE, 0, 0, 0, 1, 5\nSENSE,1, 1,0,1, 3\nBASE, 0, -1, -1, 0, 0\n")
    assert load_mset_csv(path).requirements.tolist() == [5, 3]
    with pytest.raises(MissionError, match=r"nope\.csv: cannot read the mission file \(No such file"):
        load_mset_csv(tmp_path / "nope.csv")


def test_binary_file_is_refused(tmp_path):
    path = tmp_path / "bin.csv"
    path.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(MissionError, match="bin.csv"):
        load_mset_csv(path)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.text(alphabet=st.sampled_from(list("SENBA,.-0123456789 \ninfaxyztpe")), max_size=200))
def test_fuzzed_mission_files_only_raise_mission_error(tmp_path, text):
    path = tmp_path / "fuzz.csv"
    path.write_text(HEADER + text)
    try:
        m = load_mset_csv(path)
    except MissionError as exc:
        assert "fuzz.csv" in str(exc)
    else:
        assert m.n_cells >= 1 and m.n_bases >= 1 and np.all(m.requirements >= 0)


def test_mission_object_validates_itself():
    with pytest.raises(MissionError, match="no base"):
        Mission(name="x", cell_centres=[(0, 0)], cell_sizes=[1, 1], requirements=[1], bases=np.empty((0, 2)),
                arena=(-2, -2, 2, 2))
    with pytest.raises(MissionError, match="outside the arena"):
        Mission(name="x", cell_centres=[(0, 0)], cell_sizes=[1, 1], requirements=[1], bases=[(5, 5)],
                arena=(-2, -2, 2, 2))
    with pytest.raises(MissionError, match="overlap"):
        Mission(name="x", cell_centres=[(0, 0), (0.5, 0)], cell_sizes=[1, 1], requirements=[1, 1],
                bases=[(1, 1)], arena=(-2, -2, 2, 2))


def test_a_mission_of_twenty_thousand_cells_is_validated_without_an_m_by_m_array():
    tracemalloc.start()
    m = grid(100, 200, "regular")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert m.n_cells == 20_000
    assert peak < 50 * 2**20, f"validating 20,000 cells peaked at {peak / 2**20:.0f} MB"
    centres = m.cell_centres.copy()
    centres[12_345] += (0.3, 0.2)
    with pytest.raises(MissionError, match=r"^big: cells 12345 and 12346 overlap$"):
        Mission(name="big", cell_centres=centres, cell_sizes=m.cell_sizes, requirements=m.requirements,
                bases=m.bases, arena=m.arena)


def test_a_large_mission_file_loads_and_its_overlaps_are_named(tmp_path):
    side = 150
    k = np.arange(side * side)
    rows = [f"SENSE,{i},{i % side},{i // side},1,{i % 7}" for i in k]
    bases = ["BASE,0,-1,-1,0,0", f"BASE,1,{side},{side},0,0"]
    path = write(tmp_path, HEADER + "\n".join(rows + bases) + "\n")
    m = load_mset_csv(path)
    assert m.n_cells == side * side and m.n_bases == 2 and m.cell_sizes[0].tolist() == [1.0, 1.0]
    assert m.requirements[-1] == (side * side - 1) % 7
    rows[9_000] = f"SENSE,9000,{9_000 % side + 0.5},{9_000 // side},1,3"
    path = write(tmp_path, HEADER + "\n".join(rows + bases) + "\n")
    with pytest.raises(MissionError, match=r"m\.csv:9003: cell 9001 overlaps cell 9000 \(line 9002\) "
                                           r"with cell size 1 x 1 m"):
        load_mset_csv(path, cell_size=1.0)


def test_parallel_env_accepts_a_name_a_path_or_a_mission(tmp_path):
    path = write(tmp_path, GOOD)
    for mission in ("testbed", "grid3x3-gaussian", str(path), path, make_testbed(seed=4)):
        env = mset_env.parallel_env(mission=mission, n_drones=2)
        env.reset(seed=0)
    assert mset_env.parallel_env("testbed", mission_seed=7).mission.requirements.tolist() == \
        make_testbed(seed=7).requirements.tolist()
    with pytest.raises(MissionError, match="unknown mission 'moon'"):
        resolve_mission("moon")


# ----------------------------------------------------------------------------- pNEUMA

PNEUMA_HEADER = "track_id; type; traveled_d; avg_speed; lat; lon; speed; lon_acc; lat_acc; time\n"


def pneuma_line(track, samples):
    groups = "; ".join(f"{lat}; {lon}; 10.0; 0.1; 0.0; {t}" for lat, lon, t in samples)
    return f"{track}; Car; 100.0; 20.0; {groups};\n"


def test_pneuma_counts_vehicles_per_cell_in_area_and_window(tmp_path):
    text = PNEUMA_HEADER
    # vehicle 1 stays in the south-west cell; vehicle 2 crosses from south-west to north-east
    text += pneuma_line(1, [(37.9800, 23.7300, 0.0), (37.9801, 23.7301, 0.04), (37.9802, 23.7302, 0.08)])
    text += pneuma_line(2, [(37.9800, 23.7300, 0.0), (37.9809, 23.7309, 5.0)])
    path = write(tmp_path, text, "pneuma.csv")
    area = (37.9800, 23.7300, 37.9810, 23.7310)
    counts, _ = pneuma_counts(path, 2, 2, area=area)
    assert counts.tolist() == [[2, 0], [0, 1]]
    samples, _ = pneuma_counts(path, 2, 2, area=area, count="samples")
    assert samples.tolist() == [[4, 0], [0, 1]]
    early, _ = pneuma_counts(path, 2, 2, area=area, window_s=(0.0, 1.0))
    assert early.tolist() == [[2, 0], [0, 0]]
    m = load_pneuma(path, 2, 2, area=area, cell_size_m=0.5, scale_to=10)
    assert m.n_cells == 4 and m.requirements.max() == 10
    real = load_pneuma(path, 2, 2, area=area)
    assert 40 < real.cell_sizes[0, 0] < 60  # 0.0005 deg of latitude is about 55 m


@pytest.mark.parametrize("text, pattern", [
    (PNEUMA_HEADER, "the file has no vehicle"),
    (PNEUMA_HEADER + "1; Car; 1.0; 2.0; 37.98; 23.73; 1.0\n", r"pneuma\.csv:2: expected track_id"),
    (PNEUMA_HEADER + "1; Car; 1.0; 2.0; 37.98; x23; 1.0; 0; 0; 0.0\n", r"pneuma\.csv:2: value 'x23' is not a number"),
    (PNEUMA_HEADER + "1; Car; 1.0; 2.0; 37.98; nan; 1.0; 0; 0; 0.0\n", r"pneuma\.csv:2: a position or time is not finite"),
])
def test_bad_pneuma_files(tmp_path, text, pattern):
    path = write(tmp_path, text, "pneuma.csv")
    with pytest.raises(MissionError, match=pattern):
        pneuma_counts(path, 3, 3)


def test_pneuma_window_without_samples(tmp_path):
    path = write(tmp_path, PNEUMA_HEADER + pneuma_line(1, [(37.98, 23.73, 0.0)]), "pneuma.csv")
    with pytest.raises(MissionError, match="no vehicle position in the chosen time window"):
        pneuma_counts(path, 2, 2, window_s=(10, 20))


def test_pneuma_area_mapped_onto_the_testbed(tmp_path):
    text = PNEUMA_HEADER + "".join(pneuma_line(k, [(37.98 + 0.0001 * k, 23.73 + 0.00005 * k, 0.0)]) for k in range(30))
    path = write(tmp_path, text, "pneuma.csv")
    counts, _ = pneuma_counts(path, 2, 3)
    m = make_testbed(requirements=counts.ravel())
    assert m.requirements.sum() == 30 and m.n_cells == 6
