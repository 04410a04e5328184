"""Traffic demand for a built network: vehicle types and per-class trip files (SUMO randomTrips.py).

`build_demand(net, seed, duration_s, workdir)` draws the demand parameters of the network's
family from `seed` (numpy's default_rng) and writes a vType file (`_CAR_TYPES`, `_HEAVY_TYPES`,
plus bicycles and pedestrians for the city families) and per-class trip files made with SUMO's
`tools/randomTrips.py`; see `Demand` for which file goes where. Determinism and atomicity as
in `pipeline.synth.sumo` (every tool gets `--seed`; scratch folder, `os.replace`).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.synth.networks import CITY_FAMILIES, FAMILIES, Network, check_family
from pipeline.synth.sumo import Scratch, finalize, run_parallel, sumo_home
from pipeline.util.input_error import InputError


def _r(x: float, nd: int = 2) -> float:
    return round(float(x), nd)


@dataclass(frozen=True)
class Demand:
    """Traffic demand for one network.

    route_files:      trip/person files for `sumo -r` (comma-joined), one per class and role:
                      `*.car.rou.xml` (passenger cars, type distribution "car") and
                      `*.heavy.rou.xml` (trucks and buses, distribution "heavy") entering over
                      the whole run; `*.init.rou.xml` (all motor classes, distribution "mix":
                      vehicles already on the roads at t = 0); for city families also
                      `*.bike.rou.xml` (type "bicycle") and `*.ped.rou.xml` (persons of type
                      "ped"; a burst in the first seconds, then a steady rate).
    additional_files: the vType file for `sumo -a` (the trips refer to its types and type
                      distributions, so it must be loaded with them; it is not a route file).
    params:           the demand parameters drawn from the seed (rates in vehicles per hour).
    """

    route_files: list[Path]
    additional_files: list[Path]
    params: dict


# Vehicle types. Sizes in metres; lane changes: SUMO's continuous lane change takes the
# caller's --lanechange.duration; the lc* attributes make drivers change lanes for their route
# early (lcStrategic), for speed (lcSpeedGain) and keep right (lcKeepRight). `impatience`: a
# driver waiting at a stop sign accepts shorter gaps as the wait grows, so a busy major road
# cannot hold a minor approach forever (SUMO runs with --time-to-teleport -1).
_LC = 'lcStrategic="1.0" lcCooperative="1.0" lcSpeedGain="1.0" lcKeepRight="1.0" lcAssertive="1.0" impatience="0.5"'
# Krauss (SUMO's default car-following model) with mild driver imperfection (sigma).
_CF = 'carFollowModel="Krauss" sigma="0.2"'
_CAR = f'vClass="passenger" {_CF} accel="2.6" decel="4.5" emergencyDecel="9.0" tau="1.2" minGap="2.5"'
_TRUCK = f'{_CF} decel="4.0" emergencyDecel="7.0" tau="1.5" minGap="3.0"'
_CAR_TYPES = (  # id, length, width, height, probability
    ("car_compact", 4.10, 1.75, 1.45, 0.30),
    ("car_sedan", 4.70, 1.83, 1.45, 0.40),
    ("car_suv", 4.90, 1.95, 1.75, 0.20),
    ("car_van", 5.30, 2.00, 1.95, 0.10),
)


_HEAVY_TYPES = (  # id, vClass, accel, length, width, height, share within its class
    ("truck_box", "truck", 1.3, 10.00, 2.50, 3.40, 0.6),
    ("truck_semi", "truck", 1.0, 12.00, 2.55, 3.80, 0.4),
    ("bus", "bus", 1.2, 12.00, 2.55, 3.10, 1.0),
)


def _vtypes_xml(family: str, truck_share: float, bus_share: float) -> str:
    """vTypes and the distributions the trips refer to: "car", "heavy" (trucks and buses) and
    "mix" (all motor vehicles in their traffic shares, for the initial population)."""
    heavy = truck_share + bus_share
    lines = ["<additional>", '    <vTypeDistribution id="car">']
    mix_ids, mix_p = [], []
    for vid, length, width, height, prob in _CAR_TYPES:
        lines.append(
            f'        <vType id="{vid}" {_CAR} length="{length:.2f}" width="{width:.2f}" height="{height:.2f}"'
            f' maxSpeed="50.0" speedFactor="normc(1.00,0.10,0.75,1.30)" {_LC} latAlignment="center"'
            f' probability="{prob:.4f}"/>'
        )
        mix_ids.append(vid)
        mix_p.append(prob * (1 - heavy))
    lines += ["    </vTypeDistribution>", '    <vTypeDistribution id="heavy">']
    for vid, vclass, accel, length, width, height, share in _HEAVY_TYPES:
        p_class = share * (truck_share if vclass == "truck" else bus_share)
        lines.append(
            f'        <vType id="{vid}" vClass="{vclass}" {_TRUCK} accel="{accel:.1f}" length="{length:.2f}"'
            f' width="{width:.2f}" height="{height:.2f}" maxSpeed="25.0" speedFactor="normc(0.95,0.05,0.80,1.10)"'
            f' {_LC} latAlignment="center" probability="{p_class / heavy:.4f}"/>'
        )
        mix_ids.append(vid)
        mix_p.append(p_class)
    lines.append("    </vTypeDistribution>")
    lines.append(
        f'    <vTypeDistribution id="mix" vTypes="{" ".join(mix_ids)}"'
        f' probabilities="{" ".join(f"{v:.4f}" for v in mix_p)}"/>'
    )
    if family in CITY_FAMILIES:
        lines += [
            f'    <vType id="bicycle" vClass="bicycle" {_CF} accel="1.2" decel="3.0"'
            ' emergencyDecel="5.0" tau="1.0" minGap="1.0" length="1.70" width="0.60" height="1.70"'
            ' maxSpeed="6.5" speedFactor="normc(0.90,0.15,0.50,1.20)" lcStrategic="1.0" lcKeepRight="2.0"'
            ' impatience="0.5" latAlignment="right"/>',
            '    <vType id="ped" vClass="pedestrian" length="0.30" width="0.50" height="1.75" minGap="0.25"'
            ' maxSpeed="2.0" speedFactor="normc(1.00,0.12,0.60,1.40)"/>',
        ]
    lines.append("</additional>")
    return "\n".join(lines) + "\n"


# Demand ranges per family: motor vehicles per hour per lane of each entering road (per road for
# roundabouts, whose capacity is set by the ring more than by the approach lanes), share of
# trucks and buses, share of departures inside the network (city: parking, side streets),
# bicycles per hour per entering road, pedestrians per hour per km of road.
_DEMAND = {
    "grid": {"q": (40, 110), "truck": (0.03, 0.08), "bus": (0.01, 0.03), "inner": (0.1, 0.25),
             "bike": (10, 40), "ped": (100, 300)},
    "roundabout": {"q": (120, 280), "per_road": True, "truck": (0.03, 0.08), "bus": (0.01, 0.03), "inner": (0.0, 0.1),
                   "bike": (10, 40), "ped": (100, 300)},
    "rural": {"q": (150, 400), "truck": (0.08, 0.15), "bus": (0.005, 0.02), "inner": (0.0, 0.0)},
    "highway": {"q": (500, 1100), "truck": (0.10, 0.20), "bus": (0.005, 0.02), "inner": (0.0, 0.0)},
    "tjunction": {"q": (80, 200), "truck": (0.03, 0.08), "bus": (0.01, 0.03), "inner": (0.05, 0.2),
                  "bike": (10, 40), "ped": (100, 300)},
}  # fmt: skip


def _count_trips(path: Path) -> int:
    data = path.read_bytes() if path.is_file() else b""
    return data.count(b"<trip ") + data.count(b"<person ")


def _write_weights(path: Path, weights: dict[str, float]) -> None:
    rows = "".join(f'        <edge id="{eid}" value="{w:.4f}"/>\n' for eid, w in weights.items() if w > 0)
    path.write_text(f'<edgedata>\n    <interval id="w" begin="0" end="1e9">\n{rows}    </interval>\n</edgedata>\n')


def build_demand(net: Network, seed: int, duration_s: float, workdir: Path) -> Demand:
    """Write the vType file and the trip files for `net` (departures in [0, duration_s)).

    Files are `workdir/<family>_<netseed>.d<seed>.*.xml`; see `Demand` for which goes to
    `sumo -r` and which to `-a`. Motor vehicles enter at the network's open ends (weighted by
    lanes and road priority; city families also start and end some trips inside, like cars
    leaving a parking spot) with randomised (binomial) departure times, plus an initial
    population already on the roads at t = 0 so the network is not empty at the start.
    Bicycles (city families) start and end anywhere; pedestrians walk between random sidewalk
    positions. Trips are validated for connectivity (`randomTrips.py --validate`), SUMO routes
    them at departure. InputError if a tool fails.
    """
    import sumolib

    check_family(net.family)
    if not duration_s > 0:
        raise InputError(f"demand duration must be positive, got {duration_s}")
    seed = int(seed)
    workdir = Path(workdir)
    rng = np.random.default_rng([seed, FAMILIES.index(net.family), 7])
    spec = _DEMAND[net.family]
    city = net.family in CITY_FAMILIES
    q = float(rng.uniform(*spec["q"]))
    truck_share = float(rng.uniform(*spec["truck"]))
    bus_share = float(rng.uniform(*spec["bus"]))
    inner = float(rng.uniform(*spec["inner"]))
    bike_q = float(rng.uniform(*spec["bike"])) if city else 0.0
    ped_q = float(rng.uniform(*spec["ped"])) if city else 0.0

    try:
        road = sumolib.net.readNet(str(net.net_path))
    except Exception as exc:  # sumolib raises the XML parser's or OS errors
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"cannot read SUMO network {net.net_path}: {first}") from None
    src, dst, fill = {}, {}, {}
    inner_src, inner_dst = {}, {}
    entry_lanes = 0
    lane_km = 0.0
    speed_sum = 0.0
    bike_src: dict[str, float] = {}
    bike_dst: dict[str, float] = {}
    for e in road.getEdges():
        if e.allows("bicycle"):  # start where one can ride on, end where one can come from
            km = e.getLength() / 1000.0
            if e.getOutgoing():
                bike_src[e.getID()] = km + (0.0 if e.getIncoming() else 0.3)
            if e.getIncoming():
                bike_dst[e.getID()] = km + (0.0 if e.getOutgoing() else 0.3)
        if not e.allows("passenger"):
            continue
        lanes = sum(1 for ln in e.getLanes() if ln.allows("passenger"))
        w = lanes * max(1, e.getPriority())
        km = e.getLength() / 1000.0
        lane_km += lanes * km
        speed_sum += lanes * km * e.getSpeed()
        entry, exit_ = not e.getIncoming(), not e.getOutgoing()
        if not (city and exit_):  # a city's short exit stubs fill from the flow within seconds
            fill[e.getID()] = lanes * km
        if entry:
            src[e.getID()] = w
            entry_lanes += 1 if spec.get("per_road") else lanes
        if exit_:
            dst[e.getID()] = w
        if not entry and not exit_:  # inner roads: trips from and to parking, side streets
            inner_src[e.getID()] = inner_dst[e.getID()] = w * km * 10
    if not src or not dst:
        raise InputError(f"network {net.net_path} has no open road ends to send traffic in and out")
    n_entries = len(src)
    for base, extra in ((src, inner_src), (dst, inner_dst)):
        total, extra_total = sum(base.values()), sum(extra.values())
        if inner > 0 and extra_total > 0:
            scale = inner / (1 - inner) * total / extra_total
            base.update({k: v * scale for k, v in extra.items()})

    rate = q * entry_lanes / (1 - inner)  # motor vehicles per hour entering or starting inside
    mean_speed = speed_sum / lane_km
    # Initial population: the density of free-flowing traffic at this flow (more in a city, with
    # queues at junctions), vehicles per km of lane.
    density = q / (mean_speed * 3.6 * 0.8) * (1.5 if city else 1.0)
    n_init = max(1, round(density * lane_km))
    params = {
        "entry_flow_vph": _r(q, 1),
        "entry_flow_per": "road" if spec.get("per_road") else "lane",
        "truck_share": _r(truck_share, 3),
        "bus_share": _r(bus_share, 3),
        "inner_share": _r(inner, 3),
        "motor_vph": _r(rate, 1),
        "initial_vehicles": n_init,
        "bike_per_entry_vph": _r(bike_q, 1),
        "ped_per_km_vph": _r(ped_q, 1),
        "duration_s": float(duration_s),
    }
    stem = f"{net.family}_{net.seed}.d{seed}"
    tool = str(sumo_home() / "tools" / "randomTrips.py")
    py = sys.executable
    with Scratch(workdir, stem) as tmp:
        vtypes = tmp / "vtypes.add.xml"
        vtypes.write_text(_vtypes_xml(net.family, truck_share, bus_share))
        _write_weights(tmp / "flow.src.xml", src)
        _write_weights(tmp / "flow.dst.xml", dst)
        _write_weights(tmp / "init.src.xml", fill)
        _write_weights(tmp / "init.dst.xml", dst)
        if city:  # bicycles start and end anywhere (length-weighted), a little more at the open ends
            _write_weights(tmp / "bike.src.xml", bike_src)
            _write_weights(tmp / "bike.dst.xml", bike_dst)
        end = f"{float(duration_s):.2f}"
        specs: list[tuple[str, list[str], str | None, str]] = []  # name, options, vclass, trip attributes
        sub = np.random.SeedSequence([seed, FAMILIES.index(net.family)]).generate_state(8)

        def trips(name: str, extra: list[str], *, vclass: str | None, attrs: str) -> None:
            specs.append((name, extra, vclass, attrs))

        def job(k: int, attempt: int = 0) -> tuple[str, list[str]]:
            name, extra, vclass, attrs = specs[k]
            tool_seed = (int(sub[k]) + 7919 * attempt) % (2**31 - 1)
            args = [
                py, tool, "-n", str(net.net_path), "-a", str(vtypes), "-o", f"{name}.rou.xml",
                "-r", f"{name}.routes.xml", "--prefix", f"{name}.", "--seed", str(tool_seed), "--validate",
                "--threads", "1", "--trip-attributes", attrs, *extra,
            ]  # fmt: skip
            if vclass is not None:
                args += ["--vclass", vclass]
            return f"randomTrips.py ({name})", args

        def period(vph: float) -> str:
            return f"{3600.0 / max(vph, 1e-3):.4f}"

        flow = ["--weights-prefix", "flow", "-b", "0", "-e", end, "--binomial", "20"]
        motor_attrs = 'departLane="best" departSpeed="max"'
        heavy_share = truck_share + bus_share
        trips("car", [*flow, "-p", period(rate * (1 - heavy_share))], vclass="passenger",
              attrs=f'type="car" {motor_attrs}')  # fmt: skip
        trips("heavy", [*flow, "-p", period(rate * heavy_share)], vclass="truck",
              attrs=f'type="heavy" {motor_attrs}')  # fmt: skip
        trips("init", ["--weights-prefix", "init", "-b", "0", "-e", "1", "-p", f"{1.0 / n_init:.6f}"],
              vclass="passenger", attrs=f'type="mix" {motor_attrs} departPos="random_free"')  # fmt: skip
        if city:
            # --random-depart: exactly ceil(duration / period) bicycles at uniform random times
            bike_vph = bike_q * max(4, n_entries)
            trips("bike", ["--weights-prefix", "bike", "-b", "0", "-e", end, "--random-depart",
                           "-p", period(bike_vph)], vclass="bicycle",
                  attrs='type="bicycle" departLane="best" departSpeed="max" departPos="random_free"')  # fmt: skip
            km = max(1.5, float(net.params.get("road_km", lane_km)))
            ped_vph = ped_q * km
            # One file: in the first interval of about 5 s exactly `per_s` walkers start each second
            # (about 200 s worth of walkers already on the sidewalks), then a steady rate drawn
            # per second (--binomial).
            n_int = max(1, math.ceil(float(duration_s) / 5.0))
            interval = float(duration_s) / n_int
            per_s = max(1, math.ceil(max(5.0, ped_vph * 200.0 / 3600.0) / interval))
            periods = [f"{1.0 / per_s:.6f}"] + [period(ped_vph)] * (n_int - 1)
            trips("ped", ["--pedestrians", "-l", "--max-distance", "500", "--random-departpos",
                          "--random-arrivalpos", "-b", "0", "-e", end, "--binomial", str(per_s), "-p", *periods],
                  vclass=None, attrs='type="ped"')  # fmt: skip
        run_parallel([job(k) for k in range(len(specs))], tmp)
        for k, (name, *_rest) in enumerate(specs):
            # A tiny network can leave a class with no valid trip (e.g. every drawn bicycle trip
            # needs a U-turn); draw again with another seed, up to three times.
            for attempt in range(1, 4):
                if name == "heavy" or _count_trips(tmp / f"{name}.rou.xml") > 0:
                    break
                run_parallel([job(k, attempt)], tmp)
        finals = []
        note = f"ecd synth demand: family={net.family} net_seed={net.seed} seed={seed}, SUMO randomTrips.py"
        for name, *_rest in specs:
            out = tmp / f"{name}.rou.xml"
            if not out.is_file():
                raise InputError(f"randomTrips.py wrote no {out.name} for {net.net_path}")
            final = workdir / f"{stem}.{name}.rou.xml"
            finalize(out, final, note)
            finals.append(final)
        vt_final = workdir / f"{stem}.vtypes.add.xml"
        finalize(vtypes, vt_final, note)
    return Demand(route_files=finals, additional_files=[vt_final], params=params)
