"""Scenario pictures: what is drawn (boxes, roadgraph types, legend, window) and the PNGs written."""

from __future__ import annotations

import dataclasses
import shutil

import matplotlib.image as mpimg
import numpy as np
import pytest
import shapely
import torch
from matplotlib.collections import LineCollection, PathCollection, PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from procedural import make_scenario, write_scenarios
from shapely import affinity
from shapely.geometry import Polygon, box

from pipeline.store.ingest_jobs import IngestConfig, run
from pipeline.store.loader import ScenarioStore
from pipeline.viz.scene_picture import (
    OBJECT_STYLE,
    ROADGRAPH_STYLE,
    SDC_COLOR,
    SDC_LABEL,
    SDC_PATH_LABEL,
    SIGNAL_STYLE,
    draw_scenario,
    png_name,
    render_grid_png,
    render_scenario_png,
    render_store,
    roadgraph_polylines,
)
from pipeline.womd.features import encode_scenario
from pipeline.womd.tfrecord import TFRecordWriter
from sim.errors import UserError

WOMD_RENDER = "/tmp/ecd_render_womd.png"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
OTHER_LABELS = {label for _, label in OBJECT_STYLE.values()} | {label for _, label in SIGNAL_STYLE.values()}
OTHER_LABELS |= {SDC_LABEL, SDC_PATH_LABEL}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("render")
    path = write_scenarios(tmp / "proc.tfrecord", 3, seed=5, prefix="proc")
    assert run(IngestConfig(sources=(str(path),), out=tmp / "store")).finalized
    return tmp / "store"


@pytest.fixture(scope="module")
def batch(store):
    reader = ScenarioStore(store)
    return reader.load("train", reader.ids("train"))


def _replace(scenario, **parts):
    """Scenario with sub-trees replaced: parts = {"log": {"valid": ...}, ...}."""
    return dataclasses.replace(
        scenario, **{name: dataclasses.replace(getattr(scenario, name), **f) for name, f in parts.items()}
    )


def _axes():
    return Figure(figsize=(6, 6)).add_subplot()


def _by_gid(ax, gid):
    found = [c for c in ax.get_children() if c.get_gid() == gid]
    assert len(found) <= 1
    return found[0] if found else None


def _legend_labels(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def _sdc_xy(scenario, b, t):
    return scenario.log.xyz[b, int(scenario.objects.sdc_index[b]), t, :2].double().numpy()


# ---------------------------------------------------------------- render_store


@pytest.mark.slow  # seconds: left out of the quick tier
def test_render_store_one_png_per_scenario(store, tmp_path):
    ids = ScenarioStore(store).ids("train")
    paths = render_store(store, "train", tmp_path / "png")
    assert paths == [tmp_path / "png" / f"{i}.png" for i in ids]
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == sorted(f"{i}.png" for i in ids)
    for p in paths:
        data = p.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000


@pytest.mark.slow  # seconds: left out of the quick tier
def test_render_store_filters(store, tmp_path):
    ids = ScenarioStore(store).ids("train")
    names = lambda paths: [p.stem for p in paths]  # noqa: E731
    assert names(render_store(store, "train", tmp_path / "a", ids=[ids[2], ids[0], ids[2]])) == [ids[2], ids[0]]
    assert names(render_store(store, "train", tmp_path / "b", match=r"0000[12]$")) == ids[1:]
    assert names(render_store(store, "train", tmp_path / "c", limit=1)) == ids[:1]
    assert names(render_store(store, "train", tmp_path / "d", match="0000[12]", limit=1)) == ids[1:2]
    assert names(render_store(store, "train", tmp_path / "e", ids=[ids[0], ids[1]], match="1")) == ids[1:2]
    assert render_store(store, "train", tmp_path / "f", match="no-such-id") == []
    assert render_store(store, "train", tmp_path / "g", limit=0) == []
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == sorted([f"{ids[0]}.png", f"{ids[2]}.png"])


def test_render_store_errors(store, tmp_path):
    ids = ScenarioStore(store).ids("train")
    out = tmp_path / "out"
    with pytest.raises(UserError, match="no scenario 'nope'"):
        render_store(store, "train", out, ids=[ids[0], "nope"])
    with pytest.raises(UserError, match="no split 'val'"):
        render_store(store, "val", out)
    with pytest.raises(UserError, match="not a scenario store"):
        render_store(tmp_path / "missing", "train", out)
    with pytest.raises(UserError, match="regular expression"):
        render_store(store, "train", out, match="(")
    with pytest.raises(UserError, match="limit"):
        render_store(store, "train", out, limit=-1)
    with pytest.raises(UserError, match="t=91"):
        render_store(store, "train", out, t=91)
    with pytest.raises(UserError, match="view"):
        render_store(store, "train", out, view=0.0)
    assert not out.exists() or not any(out.iterdir())  # nothing written before the error


@pytest.mark.slow  # seconds: left out of the quick tier
def test_file_names_sanitised_and_distinct(tmp_path):
    assert png_name("a3bb37c25ce56418") == "a3bb37c25ce56418"
    assert png_name("file:12/x y") == "file_12_x_y"
    assert png_name("..") == "_."
    long = png_name("x" * 400)
    assert len(long) < 200 and long != png_name("x" * 401)
    path = tmp_path / "odd.tfrecord"
    with TFRecordWriter(path) as w:
        for k, sid in enumerate(("run/1", "run:1", "RUN_1")):
            w.write(encode_scenario(make_scenario(k, sid)))
    run(IngestConfig(sources=(str(path),), out=tmp_path / "store"))
    paths = render_store(tmp_path / "store", "train", tmp_path / "png")
    assert paths[0].name == "run_1.png"
    assert len({p.name.lower() for p in paths}) == 3  # distinct on case-insensitive file systems too
    assert all(p.parent == tmp_path / "png" and p.is_file() for p in paths)


# ---------------------------------------------------------------- draw_scenario


def test_polylines_match_a_loop_reference(batch):
    # cut the roadgraph with invalid points inside polylines and a type change inside one id
    b = 1
    valid = batch.roadgraph.valid.clone()
    valid[b, 100:105] = False
    valid[b, 700] = False
    types = batch.roadgraph.type.clone()
    types[b, 300:320] = 18
    scenario = _replace(batch, roadgraph={"valid": valid, "type": types})
    expected: dict[int, list[np.ndarray]] = {}
    rg = scenario.roadgraph
    run_pts: list = []
    prev = None
    for i in range(rg.valid.shape[1]):  # reference: a point loop
        key = (int(rg.id[b, i]), int(rg.type[b, i])) if bool(rg.valid[b, i]) else None
        if key != prev and run_pts:
            expected.setdefault(prev[1], []).append(np.array(run_pts))
            run_pts = []
        if key is not None:
            run_pts.append(rg.xyz[b, i, :2].double().numpy())
        prev = key
    if run_pts:
        expected.setdefault(prev[1], []).append(np.array(run_pts))
    got = roadgraph_polylines(scenario, b)
    assert list(got) == sorted(expected)
    for k in expected:
        assert len(got[k]) == len(expected[k])
        for g, e in zip(got[k], expected[k], strict=True):
            np.testing.assert_array_equal(g, e)


@pytest.mark.parametrize("t", [0, 10, 90])
def test_one_box_per_object_valid_at_t(batch, t):
    b = 0
    sdc = int(batch.objects.sdc_index[b])
    valid = batch.log.valid.clone()
    others = [a for a in torch.nonzero(valid[b, :, t]).flatten().tolist() if a != sdc]
    valid[b, others[0], t] = False  # one object missing at t only
    scenario = _replace(batch, log={"valid": valid})
    ax = _axes()
    draw_scenario(ax, scenario, b, t)
    boxes = _by_gid(ax, "objects")
    assert isinstance(boxes, PolyCollection)
    n = int(valid[b, :, t].sum())
    assert len(boxes.get_paths()) == n == len(others)  # others minus one, plus the SDC
    assert len(_by_gid(ax, "headings").get_segments()) == n

    # every box equals the shapely reference box of its object; the SDC box is the red one
    edges = boxes.get_edgecolors()
    is_red = np.all(np.isclose(edges, to_rgba(SDC_COLOR)), axis=1)
    assert is_red.sum() == 1
    dims, yaw, xy = batch.log.dims[b].double(), batch.log.yaw[b, :, t].double(), batch.log.xyz[b, :, t, :2].double()
    slots = [a for a in torch.nonzero(valid[b, :, t]).flatten().tolist() if a != sdc] + [sdc]
    for path, a, red in zip(boxes.get_paths(), slots, is_red, strict=True):
        ref = box(-dims[a, 0] / 2, -dims[a, 1] / 2, dims[a, 0] / 2, dims[a, 1] / 2)
        ref = affinity.translate(affinity.rotate(ref, float(yaw[a]), origin=(0, 0), use_radians=True), *xy[a].tolist())
        drawn = Polygon(path.vertices[:4])
        assert shapely.symmetric_difference(drawn, ref).area < 1e-6 * ref.area
        assert bool(red) == (a == sdc)
        vehicle = to_rgba(OBJECT_STYLE[1][0])
        assert red or np.allclose(edges[slots.index(a)], vehicle)
    assert np.allclose(boxes.get_facecolors()[is_red][0, :3], to_rgba(SDC_COLOR)[:3])


def test_legend_lists_exactly_the_types_present(batch):
    b = 0
    rg = batch.roadgraph
    present = set(rg.type[b][rg.valid[b]].tolist())
    assert present == {2, 6, 15}
    ax = _axes()
    draw_scenario(ax, batch, b)
    labels = _legend_labels(ax)
    road = [label for label in labels if label not in OTHER_LABELS]
    assert road == [ROADGRAPH_STYLE[k]["label"] for k in sorted(present)]
    assert [label for label in labels if label in OTHER_LABELS] == ["vehicle", SDC_LABEL, SDC_PATH_LABEL]
    for k in present:
        assert isinstance(_by_gid(ax, f"roadgraph-{k}"), LineCollection)

    # without the valid type-6 points, "broken white" goes; new types 17, 18, 19 and an unknown 42 come
    valid = rg.valid.clone()
    valid[b] &= rg.type[b] != 6
    types = rg.type.clone()
    lane = torch.nonzero(rg.type[b] == 2).flatten()
    types[b, lane[:4]] = 17  # four stop-sign points at the start of the first lane
    types[b, lane[20:24]] = 18
    types[b, lane[40:44]] = 19
    types[b, lane[60:70]] = 42
    scenario = _replace(batch, roadgraph={"valid": valid, "type": types})
    ax = _axes()
    draw_scenario(ax, scenario, b)
    road = [label for label in _legend_labels(ax) if label not in OTHER_LABELS]
    assert road == [ROADGRAPH_STYLE[k]["label"] for k in (2, 15, 17, 18, 19)] + ["type 42"]
    assert _by_gid(ax, "roadgraph-6") is None
    assert isinstance(_by_gid(ax, "roadgraph-18"), PolyCollection)
    assert len(_by_gid(ax, "roadgraph-18").get_paths()) == 1
    stops = _by_gid(ax, "roadgraph-17")
    assert isinstance(stops, PathCollection) and len(stops.get_offsets()) == 4
    # the lane run split around the inserted types: 2 -> 17, 2, 18, 2, 19, 2, 42, 2 (and the other lanes)
    lanes = int(torch.unique(rg.id[b][rg.type[b] == 2]).numel())
    assert len(_by_gid(ax, "roadgraph-2").get_paths()) == lanes + 3


def test_window(batch):
    b = 2
    ax = _axes()
    draw_scenario(ax, batch, b, 30, view=20.0)
    x, y = _sdc_xy(batch, b, 30)
    assert ax.get_xlim() == pytest.approx((x - 20, x + 20))
    assert ax.get_ylim() == pytest.approx((y - 20, y + 20))
    assert ax.get_aspect() == 1.0
    assert str(30) in ax.get_title("left") and batch.scenario_id[b] in ax.get_title("left")
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"

    ax = _axes()
    draw_scenario(ax, batch, b, view=None, title="family A")
    pts = batch.roadgraph.xyz[b][batch.roadgraph.valid[b]][:, :2].double().numpy()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 < pts[:, 0].min() and x1 > pts[:, 0].max() and y0 < pts[:, 1].min() and y1 > pts[:, 1].max()
    assert x1 - x0 == pytest.approx(y1 - y0)
    assert x1 - x0 < np.ptp(pts, axis=0).max() + 20  # fitted, not a fixed huge window
    assert ax.get_title("left").startswith("family A")

    with pytest.raises(UserError, match="t=91"):
        draw_scenario(_axes(), batch, b, 91)
    with pytest.raises(IndexError):
        draw_scenario(_axes(), batch, 3)


def test_sdc_path_covers_its_valid_steps(batch):
    b = 1
    sdc = int(batch.objects.sdc_index[b])
    valid = batch.log.valid.clone()
    valid[b, sdc, 60:] = False  # the SDC leaves the log after step 59
    scenario = _replace(batch, log={"valid": valid})
    ax = _axes()
    draw_scenario(ax, scenario, b)
    path = _by_gid(ax, "sdc-path")
    np.testing.assert_allclose(path.get_xydata(), batch.log.xyz[b, sdc, :60, :2].double().numpy(), atol=1e-9)
    assert to_rgba(path.get_color()) == to_rgba(SDC_COLOR)
    np.testing.assert_allclose(_by_gid(ax, "sdc-dot").get_xydata()[0], _sdc_xy(batch, b, 10))

    # at t = 70 the SDC is gone: no SDC box or legend entry, the window follows its last valid step
    ax = _axes()
    draw_scenario(ax, scenario, b, 70, view=20.0)
    x, y = _sdc_xy(batch, b, 59)
    assert ax.get_xlim() == pytest.approx((x - 20, x + 20)) and ax.get_ylim() == pytest.approx((y - 20, y + 20))
    edges = _by_gid(ax, "objects").get_edgecolors()
    assert len(edges) == int(valid[b, :, 70].sum()) and not np.isclose(edges, to_rgba(SDC_COLOR)).all(axis=1).any()
    assert SDC_LABEL not in _legend_labels(ax) and SDC_PATH_LABEL in _legend_labels(ax)
    assert _by_gid(ax, "sdc-dot") is None


# ---------------------------------------------------------------- PNGs


def _distinct_colours(img: np.ndarray) -> set[tuple[int, ...]]:
    return set(map(tuple, (img[..., :3].reshape(-1, 3) * 255).round().astype(int) // 16))


@pytest.mark.slow  # seconds: left out of the quick tier
def test_png_is_not_blank(batch, tmp_path):
    path = render_scenario_png(batch, 0, tmp_path / "one.png", dpi=80)
    img = mpimg.imread(path)  # (H, W, 4) float in [0, 1]
    assert img.shape[0] > 300 and img.shape[1] > 300
    rgb = img[..., :3]
    assert len(_distinct_colours(img)) >= 12
    red = np.all(np.abs(rgb - np.array(to_rgba(SDC_COLOR)[:3])) < 0.04, axis=-1)
    blue = np.all(np.abs(rgb - np.array(to_rgba(OBJECT_STYLE[1][0])[:3])) < 0.04, axis=-1)
    black = np.all(rgb < 0.15, axis=-1)
    white = np.all(rgb > 0.97, axis=-1)
    assert red.sum() > 20 and blue.sum() > 20 and black.sum() > 200
    assert 0.5 < white.mean() < 0.97  # mostly white paper, but drawn on


@pytest.mark.slow  # seconds: left out of the quick tier
def test_grid_png(batch, tmp_path):
    panels = [(batch, b, f"panel {b}") for b in range(3)] + [(batch, 0, "again")]
    path = render_grid_png(panels, tmp_path / "grid.png", view=30.0, cols=3, dpi=60)
    img = mpimg.imread(path)
    h, w = img.shape[:2]
    assert w > 1.5 * h  # 3 columns, 2 rows (plus the legend)
    assert len(_distinct_colours(img)) >= 12
    with pytest.raises(UserError, match="no panels"):
        render_grid_png([], tmp_path / "empty.png")


@pytest.mark.slow  # seconds: left out of the quick tier
def test_womd_sample_renders(womd_sample, tmp_path):
    run(IngestConfig(sources=(str(womd_sample),), out=tmp_path / "store"))
    (path,) = render_store(tmp_path / "store", "train", tmp_path / "png")
    assert path.name == "a3bb37c25ce56418.png"
    shutil.copyfile(path, WOMD_RENDER)

    scenario = ScenarioStore(tmp_path / "store").load("train", ["a3bb37c25ce56418"])
    ax = _axes()
    draw_scenario(ax, scenario, 0)
    assert len(_by_gid(ax, "objects").get_paths()) == 73
    road = [label for label in _legend_labels(ax) if label not in OTHER_LABELS]
    assert road == [ROADGRAPH_STYLE[k]["label"] for k in (2, 3, 6, 7, 11, 12, 15, 16)]
    img = mpimg.imread(path)
    assert len(_distinct_colours(img)) >= 20
