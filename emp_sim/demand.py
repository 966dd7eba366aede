"""Traffic demand for `emp simulate`: vehicle types with SUMO driver models, and seeded random trips.

Trips are drawn the way SUMO's randomTrips.py draws them (origin and destination edges weighted by
length and lane count, a minimum trip distance, Poisson departures), but here, in one pass over the
network we already parsed, from a numpy generator seeded by the user's seed. Endpoints are drawn from
the largest strongly connected part of the network for each vehicle class (connected part for
pedestrians), so every trip has a route. Each trip draws a concrete vehicle type, so the type, label
and size of every object are known here and end up in tracks.parquet.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np


@dataclass(frozen=True)
class AgentType:
    type_id: str  # SUMO vType id; the FCD's `type` column
    label: str  # the class label written to tracks.parquet
    share: float  # probability within its group
    length: float  # m
    width: float  # m
    attrs: dict[str, str]  # further vType attributes: driver model, dynamics, speed distribution


@dataclass(frozen=True)
class AgentGroup:
    name: str  # also the prefix of the object ids
    vclass: str  # SUMO vehicle class the endpoints must allow
    per_km_minute: float  # departures per simulated minute per km of usable edges
    min_trip_m: float
    speed_weighted: bool  # trucks and buses prefer main roads
    types: tuple[AgentType, ...]

    @property
    def is_person(self) -> bool:
        return self.vclass == "pedestrian"


def _t(type_id: str, label: str, share: float, length: float, width: float, **attrs: str) -> AgentType:
    return AgentType(type_id, label, share, length, width, attrs)


# Sizes are typical European values; driver models mix SUMO's Krauss, IDM and EIDM car-following models
# with per-driver speed factors (drivers exceed or keep below the limit) and imperfection (sigma).
GROUPS: tuple[AgentGroup, ...] = (
    AgentGroup(
        "car",
        "passenger",
        5.0,
        250.0,
        False,
        (
            _t(
                "car_compact",
                "car",
                0.35,
                4.1,
                1.75,
                carFollowModel="Krauss",
                sigma="0.5",
                tau="1.0",
                accel="2.6",
                decel="4.5",
                speedFactor="normc(1.05,0.1,0.7,1.4)",
            ),
            _t(
                "car_sedan",
                "car",
                0.35,
                4.7,
                1.85,
                carFollowModel="IDM",
                tau="1.2",
                accel="2.0",
                decel="3.5",
                speedFactor="normc(1.0,0.1,0.7,1.3)",
            ),
            _t(
                "car_suv",
                "car",
                0.18,
                4.9,
                2.0,
                carFollowModel="Krauss",
                sigma="0.3",
                tau="1.4",
                accel="2.2",
                decel="4.0",
                speedFactor="normc(0.95,0.08,0.7,1.2)",
            ),
            _t(
                "van",
                "van",
                0.12,
                5.3,
                2.05,
                carFollowModel="EIDM",
                tau="1.3",
                accel="1.8",
                decel="3.5",
                speedFactor="normc(0.95,0.08,0.7,1.2)",
                guiShape="delivery",
            ),
        ),
    ),
    AgentGroup(
        "truck",
        "truck",
        0.4,
        400.0,
        True,
        (
            _t(
                "truck_rigid",
                "truck",
                0.6,
                8.5,
                2.5,
                carFollowModel="Krauss",
                sigma="0.4",
                tau="1.5",
                accel="1.3",
                decel="4.0",
                maxSpeed="25",
                minGap="3.0",
                speedFactor="normc(0.95,0.05,0.8,1.1)",
                guiShape="truck",
            ),
            _t(
                "truck_semi",
                "truck",
                0.4,
                16.5,
                2.55,
                carFollowModel="Krauss",
                sigma="0.4",
                tau="1.6",
                accel="1.0",
                decel="4.0",
                maxSpeed="25",
                minGap="3.0",
                speedFactor="normc(0.95,0.05,0.8,1.1)",
                guiShape="truck/semitrailer",
            ),
        ),
    ),
    AgentGroup(
        "bus",
        "bus",
        0.15,
        400.0,
        True,
        (
            _t(
                "bus_standard",
                "bus",
                0.7,
                12.0,
                2.55,
                carFollowModel="Krauss",
                sigma="0.3",
                tau="1.5",
                accel="1.2",
                decel="4.0",
                maxSpeed="20",
                minGap="2.5",
                speedFactor="normc(0.95,0.05,0.8,1.05)",
                guiShape="bus",
            ),
            _t(
                "bus_articulated",
                "bus",
                0.3,
                18.0,
                2.55,
                carFollowModel="Krauss",
                sigma="0.3",
                tau="1.6",
                accel="1.0",
                decel="4.0",
                maxSpeed="20",
                minGap="2.5",
                speedFactor="normc(0.95,0.05,0.8,1.05)",
                guiShape="bus/flexible",
            ),
        ),
    ),
    AgentGroup(
        "moto",
        "motorcycle",
        0.3,
        250.0,
        False,
        (
            _t(
                "motorbike",
                "motorbike",
                1.0,
                2.2,
                0.9,
                carFollowModel="Krauss",
                sigma="0.6",
                tau="0.9",
                accel="4.0",
                decel="6.0",
                maxSpeed="45",
                speedFactor="normc(1.1,0.15,0.7,1.5)",
                guiShape="motorcycle",
            ),
        ),
    ),
    AgentGroup(
        "bike",
        "bicycle",
        1.0,
        150.0,
        False,
        (
            _t(
                "bicycle",
                "bicycle",
                0.7,
                1.8,
                0.65,
                accel="1.2",
                decel="3.0",
                maxSpeed="6.0",
                sigma="0.5",
                speedFactor="normc(0.9,0.2,0.5,1.3)",
                guiShape="bicycle",
            ),
            _t(
                "ebike",
                "bicycle",
                0.3,
                1.9,
                0.65,
                accel="1.6",
                decel="3.0",
                maxSpeed="7.0",
                sigma="0.5",
                speedFactor="normc(1.0,0.1,0.7,1.2)",
                guiShape="bicycle",
            ),
        ),
    ),
    AgentGroup(
        "ped",
        "pedestrian",
        2.5,
        60.0,
        False,
        (
            _t("walker", "pedestrian", 0.8, 0.25, 0.5, speedFactor="normc(1.0,0.15,0.6,1.4)"),
            _t("stroller", "pedestrian", 0.2, 0.3, 0.55, speedFactor="normc(0.75,0.1,0.5,1.0)"),
        ),
    ),
)

# Class labels written to tracks.parquet -> canonical object types (emp_data.schema.ObjectType names).
CLASS_VALUES: dict[str, str] = {
    "car": "vehicle",
    "van": "vehicle",
    "truck": "truck",
    "bus": "bus",
    "motorbike": "motorcyclist",
    "bicycle": "cyclist",
    "pedestrian": "pedestrian",
}

AGENT_TYPES: dict[str, AgentType] = {t.type_id: t for g in GROUPS for t in g.types}


@dataclass
class Demand:
    trips: dict[str, int] = field(default_factory=dict)  # group -> trips written
    usable_km: dict[str, float] = field(default_factory=dict)  # group -> km of edges endpoints come from
    skipped_groups: list[str] = field(default_factory=list)  # groups the network has no room for
    unplaced: dict[str, int] = field(default_factory=dict)  # group -> drawn trips with no reachable end


class Reachability:
    """Which edges a road user can reach from which: strongly connected components of the edge graph
    and, per component, a bit row of the components reachable from it (the condensation is acyclic,
    so one pass from the sinks up fills every row)."""

    def __init__(self, nodes: list[Any], succ: dict[Any, list[Any]]) -> None:
        self.component = _strong_components(nodes, succ)
        n = 1 + max(self.component.values(), default=-1)
        comp_succ: list[set[int]] = [set() for _ in range(n)]
        for node, targets in succ.items():
            c = self.component[node]
            comp_succ[c].update(self.component[t] for t in targets if self.component[t] != c)
        self.bits = np.zeros((n, (n + 7) // 8), dtype=np.uint8)
        index = np.arange(n)
        self.bits[index, index >> 3] = (1 << (index & 7)).astype(np.uint8)
        for c in range(n - 1, -1, -1):  # components are numbered sources first: successors come later
            for d in comp_succ[c]:
                self.bits[c] |= self.bits[d]

    def reachable(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """Elementwise: can component src[i] reach component dst[i]?"""
        return ((self.bits[src, dst >> 3] >> (dst & 7).astype(np.uint8)) & 1).astype(bool)


def _strong_components(nodes: list[Any], succ: dict[Any, list[Any]]) -> dict[Any, int]:
    """Kosaraju, iterative (city networks make deep graphs); components numbered in topological order."""
    order: list[Any] = []
    seen: set[Any] = set()
    for root in nodes:
        if root in seen:
            continue
        seen.add(root)
        stack = [(root, iter(succ.get(root, ())))]
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                stack.pop()
                order.append(node)
            elif nxt not in seen:
                seen.add(nxt)
                stack.append((nxt, iter(succ.get(nxt, ()))))
    pred: dict[Any, list[Any]] = {n: [] for n in nodes}
    for n, targets in succ.items():
        for t in targets:
            pred[t].append(n)
    component: dict[Any, int] = {}
    count = 0
    for root in reversed(order):
        if root in component:
            continue
        c = count
        count += 1
        component[root] = c
        todo = [root]
        while todo:
            for p in pred[todo.pop()]:
                if p not in component:
                    component[p] = c
                    todo.append(p)
    return component


def edge_graph(net: Any, group: AgentGroup) -> tuple[list[Any], Reachability]:
    """Normal edges a trip of this group may start or end on, and who reaches whom."""
    vclass = group.vclass
    # Vehicles link normal edge to normal edge; pedestrians also walk over internal lanes, crossings and
    # walking areas, which are then nodes of their graph.
    edges = [
        e
        for e in net.getEdges(withInternal=group.is_person)
        if any(lane.allows(vclass) for lane in e.getLanes())
    ]
    succ: dict[Any, list[Any]] = {e: [] for e in edges}
    for e in edges:
        for lane in e.getLanes():
            if not lane.allows(vclass):
                continue
            for conn in lane.getOutgoing():
                if not (conn.getToLane().allows(vclass) and conn.allows(vclass)):
                    continue
                succ[e].append(conn.getTo())
                via = conn.getViaLaneID()
                if via and group.is_person:  # pedestrians cross junctions on internal lanes
                    succ[e].append(net.getLane(via).getEdge())
    for e in edges:  # connections may lead onto edges whose lanes all forbid the class: not usable
        succ[e] = [t for t in succ[e] if t in succ]
    if group.is_person:  # pedestrians walk both ways: connectivity is undirected
        for e, targets in list(succ.items()):
            for t in targets:
                succ[t].append(e)
    reach = Reachability(edges, succ)
    min_length = 5.0 if group.is_person else 15.0  # room to depart on
    usable = [e for e in edges if e.getFunction() == "" and e.getLength() >= min_length and _fits(e, group)]
    return usable, reach


def _fits(edge: Any, group: AgentGroup) -> bool:
    """Whether a trip of this group may start or end here. Networks built without permissions let
    everybody everywhere; walkers start on a walkway of their own, cyclists on one of theirs or on a
    street of at most 60 km/h, never on a motorway."""
    own_lane = any(lane.allows(group.vclass) and not lane.allows("passenger") for lane in edge.getLanes())
    if group.is_person:
        return own_lane
    if group.vclass == "bicycle":
        return own_lane or edge.getSpeed() <= 16.7
    return True


def _endpoint_weights(edges: list[Any], group: AgentGroup) -> np.ndarray:
    length = np.array([e.getLength() for e in edges])
    lanes = np.array([sum(lane.allows(group.vclass) for lane in e.getLanes()) for e in edges])
    w = length * np.maximum(lanes, 1)
    if group.speed_weighted:  # like randomTrips --speed-exponent 2: trucks and buses use main roads
        speed = np.array([e.getSpeed() for e in edges])
        w = w * (speed / 13.89) ** 2
    return w / w.sum()


def draw_trips(
    net: Any, duration_s: float, step_s: float, rng: np.random.Generator, density: float = 1.0
) -> tuple[list[tuple[float, int, str]], Demand]:
    """Every trip of every group as (depart, group order, xml element), sorted by departure."""
    demand = Demand()
    trips: list[tuple[float, int, str]] = []
    for g_index, group in enumerate(GROUPS):
        edges, reach = edge_graph(net, group)
        km = sum(e.getLength() for e in edges) / 1000.0
        demand.usable_km[group.name] = round(km, 3)
        demand.trips[group.name] = 0
        if len(edges) < 2:
            demand.skipped_groups.append(group.name)
            continue
        n = int(rng.poisson(group.per_km_minute * density * km * duration_s / 60.0))
        weights = _endpoint_weights(edges, group)
        centre = np.array([_edge_centre(e) for e in edges])
        component = np.array([reach.component[e] for e in edges])
        src, dst = _endpoint_pairs(centre, component, reach, weights, n, group.min_trip_m, rng)
        if n > 0 and len(src) == 0:  # no origin reaches any destination far enough away
            demand.skipped_groups.append(group.name)
        demand.unplaced[group.name] = n - len(src)
        n = len(src)
        if n == 0:
            continue
        # Departures on the simulation's step grid, so the time line is the same however it is read.
        depart = np.sort(np.round(rng.uniform(0.0, duration_s - 1.0, n) / step_s) * step_s)
        types = rng.choice(len(group.types), size=n, p=[t.share for t in group.types])
        depart_frac = rng.uniform(0.1, 0.9, n)
        arrival_frac = rng.uniform(0.1, 0.9, n)
        for i in range(n):
            vtype = group.types[types[i]].type_id
            a, b = edges[src[i]], edges[dst[i]]
            oid = f"{group.name}{len(trips)}"
            if group.is_person:
                element = (
                    f'<person id="{oid}" type="{vtype}" depart="{depart[i]:.2f}" '
                    f'departPos="{depart_frac[i] * a.getLength():.2f}">'
                    f"<walk from={quoteattr(a.getID())} to={quoteattr(b.getID())} "
                    f'arrivalPos="{arrival_frac[i] * b.getLength():.2f}"/></person>'
                )
            else:
                element = (
                    f'<trip id="{oid}" type="{vtype}" depart="{depart[i]:.2f}" '
                    f"from={quoteattr(a.getID())} to={quoteattr(b.getID())} "
                    'departLane="best" departSpeed="max" departPos="random_free"/>'
                )
            trips.append((float(depart[i]), g_index, element))
        demand.trips[group.name] = n
    trips.sort(key=lambda t: (t[0], t[1]))  # stable: equal departures keep their drawing order
    return trips, demand


def _edge_centre(edge: Any) -> tuple[float, float]:
    shape = np.asarray(edge.getShape(), dtype=float)[:, :2]
    return float(shape[:, 0].mean()), float(shape[:, 1].mean())


def _endpoint_pairs(
    centre: np.ndarray,
    component: np.ndarray,
    reach: Reachability,
    weights: np.ndarray,
    n: int,
    min_trip_m: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Origin / destination indices, the destination reachable and at least min_trip_m away (shrunk
    on networks too small for it). Rejection sampling, vectorised over the trips; trips that find no
    destination in 40 rounds (an origin on an exit ramp, say) are not made."""
    span = float(np.hypot(*(centre.max(axis=0) - centre.min(axis=0))))
    min_d = min(min_trip_m, 0.4 * span)
    src = rng.choice(len(weights), size=n, p=weights)
    dst = rng.choice(len(weights), size=n, p=weights)
    for round_ in range(40):
        bad = (
            (np.hypot(*(centre[src] - centre[dst]).T) < min_d)
            | (src == dst)
            | ~reach.reachable(component[src], component[dst])
        )
        if not bad.any():
            break
        if round_ % 4 == 3:  # some origins reach little: draw those again too
            src[bad] = rng.choice(len(weights), size=int(bad.sum()), p=weights)
        dst[bad] = rng.choice(len(weights), size=int(bad.sum()), p=weights)
    else:
        keep = ~bad
        src, dst = src[keep], dst[keep]
    return src, dst


def vtype_elements() -> Iterable[str]:
    for group in GROUPS:
        for t in group.types:
            extra = " ".join(f"{k}={quoteattr(v)}" for k, v in t.attrs.items())
            yield (f'<vType id="{t.type_id}" vClass="{group.vclass}" length="{t.length}" width="{t.width}" {extra}/>')


def write_routes(path: Path, trips: list[tuple[float, int, str]]) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write("<routes>\n")
        for element in vtype_elements():
            f.write(f"    {element}\n")
        for _, _, element in trips:
            f.write(f"    {element}\n")
        f.write("</routes>\n")
