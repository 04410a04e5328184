"""`ecd synth`: realistic synthetic WOMD scenarios from SUMO traffic (the embedded default data).

Pipeline, one module per job:
    sumo.py       SUMO installation and tool running (deterministic headers, scratch folders)
    networks.py   the five family generators (netgenerate/netconvert), one params dataclass each
    demand.py     vehicle types and trip files for a network (randomTrips) -> SUMO files
    roadgraph.py  SUMO network -> WOMD roadgraph polylines (lanes, lines, edges, crosswalks, stop
                  signs), the drivable-area polygon, and traffic-signal lanes with stop points
    traffic.py    run SUMO (libsumo, 0.1 s steps) and record every vehicle and person per step,
                  converted to WOMD conventions (box centre, yaw CCW from +x in radians)
    scenarios.py  cut 91-step windows around chosen SDCs, pick the 127 nearest objects, label the
                  manoeuvre, apply the quality gate, build `WomdScenario`s
    run.py        orchestration over workers, splits from disjoint networks, summary

Coordinates are SUMO network coordinates in metres (z = 0); every output is a deterministic
function of (family, seed, options) so the same seed gives byte-identical TFRecords.
"""
