r"""The road in SUMO: the scenario's highway as a SUMO network.

:func:`build_network` writes the scenario's road as SUMO plain XML (nodes, edges,
connections) and runs ``netconvert`` on it: a main line of ``lanes`` parallel lanes
(one for the paper's road) from 0 to ``road_length`` split at every ramp node, a 100 m,
45° on-ramp merging into lane 0 (the rightmost) at each ``on_ramps`` position and an
off-ramp diverging from lane 0 at each ``off_ramps`` position; lane ``q`` of one
main-line edge continues into lane ``q`` of the next. The main line lies on ``y = 0``
with offset normalisation disabled, so a vehicle's ``x`` coordinate is its main-line
coordinate. ``netconvert`` cuts every edge back by the size of the junction at a ramp
node; a second pass shifts each on-ramp node upstream by that cut, so that the
main-line edge downstream of a merge starts *exactly* at the ramp position and a
vehicle inserted there at lane position 0 has its front bumper exactly at the entry
position. With one lane the files are those of the one-lane road before
lanes existed, byte for byte.
"""

from __future__ import annotations

import hashlib
import math
import subprocess
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from .find_sumo import SumoError, _binary, _module_exists, _sumo_version, import_sumo

if TYPE_CHECKING:
    from ...sim.scenario import Scenario

__all__ = ["Highway", "SumoNetwork", "build_network"]


@dataclass(frozen=True)
class Highway:
    """Geometry of the road with ramps.

    Parameters
    ----------
    road_length : float
        Main-line length [m].
    on_ramps, off_ramps : tuple of float
        Positions where ramps merge into / diverge from the main line [m].
    ramp_length : float
        Length of each (straight, 45°) ramp [m].
    speed_limit : float
        Lane speed [m/s] (cosmetic: speed mode 32 ignores it).
    lanes : int
        Main-line lanes (lane 0 the rightmost; the ramps join and leave it).
    """

    road_length: float = 1750.0
    on_ramps: tuple[float, ...] = (100.0, 600.0, 1100.0)
    off_ramps: tuple[float, ...] = (500.0, 1000.0, 1500.0)
    ramp_length: float = 100.0
    speed_limit: float = 33.33
    lanes: int = 1

    def __repr__(self) -> str:
        # the one-lane road's repr (and so its cache key) as before lanes existed
        lanes = f", lanes={self.lanes!r}" if self.lanes != 1 else ""
        return (f"Highway(road_length={self.road_length!r}, on_ramps={self.on_ramps!r}, "
                f"off_ramps={self.off_ramps!r}, ramp_length={self.ramp_length!r}, "
                f"speed_limit={self.speed_limit!r}{lanes})")

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> Highway:
        """The road of a :class:`cdqp.sim.Scenario`."""
        return cls(float(scenario.road_length), tuple(scenario.on_ramps),
                   tuple(scenario.off_ramps),
                   speed_limit=max(33.33, float(scenario.params.v_max)),
                   lanes=int(getattr(scenario, "lanes", 1)))

    @property
    def nodes(self) -> tuple[float, ...]:
        """Main-line node positions [m], sorted."""
        return tuple(sorted({0.0, self.road_length, *self.on_ramps, *self.off_ramps}))


@dataclass(frozen=True)
class SumoNetwork:
    """A built network: the ``.net.xml`` file and its main-line edge table.

    Attributes
    ----------
    net_file : Path
    edges : tuple of (str, float, float)
        Main-line edges ``(id, x_start, x_end)`` [m] front to back along the road (in
        increasing ``x``); the gaps between consecutive edges are junctions.
    highway : Highway
    """

    net_file: Path
    edges: tuple[tuple[str, float, float], ...]
    highway: Highway

    def locate(self, x: float) -> tuple[int, float]:
        """``(edge index, lane position [m])`` of main-line coordinate ``x``.

        Raises
        ------
        SumoError
            If ``x`` is off the road or inside a junction (SUMO cannot insert there).
        """
        for j, (_eid, x0, x1) in enumerate(self.edges):
            if x0 - 1e-9 <= x <= x1:
                return j, max(0.0, x - x0)
        raise SumoError(f"main-line position x={x:.6g} m is inside a junction or off the "
                        f"road (edges: {[(e, round(a, 3), round(b, 3)) for e, a, b in self.edges]}"
                        "); SUMO cannot insert a vehicle there")

    def route_from(self, j: int) -> list[str]:
        """Edge ids from edge ``j`` to the main-line end."""
        return [e for e, _, _ in self.edges[j:]]


def _node_id(i: int) -> str:
    return f"n{i}"


def _plain_xml(hw: Highway, shift: dict[float, float]) -> dict[str, str]:
    xs = hw.nodes
    side = hw.ramp_length / math.sqrt(2.0)
    nod = ["<nodes>"]
    for i, x in enumerate(xs):
        kind = "dead_end" if i in (0, len(xs) - 1) else "priority"
        nod.append(f'  <node id="{_node_id(i)}" x="{x + shift.get(x, 0.0):.6f}" y="0" '
                   f'type="{kind}"/>')
    for k, x in enumerate(hw.on_ramps):
        nod.append(f'  <node id="on_start_{k}" x="{x + shift.get(x, 0.0) - side:.6f}" '
                   f'y="{-side:.6f}" type="dead_end"/>')
    for k, x in enumerate(hw.off_ramps):
        nod.append(f'  <node id="off_end_{k}" x="{x + side:.6f}" y="{-side:.6f}" '
                   'type="dead_end"/>')
    nod.append("</nodes>")
    edg = ["<edges>"]
    for i in range(len(xs) - 1):
        edg.append(f'  <edge id="main_{i}" from="{_node_id(i)}" to="{_node_id(i + 1)}" '
                   f'numLanes="{hw.lanes}" speed="{hw.speed_limit:.3f}" priority="10" '
                   'spreadType="center"/>')
    idx = {x: i for i, x in enumerate(xs)}
    for k, x in enumerate(hw.on_ramps):
        edg.append(f'  <edge id="on_{k}" from="on_start_{k}" to="{_node_id(idx[x])}" '
                   f'numLanes="1" speed="{hw.speed_limit:.3f}" priority="1"/>')
    for k, x in enumerate(hw.off_ramps):
        edg.append(f'  <edge id="off_{k}" from="{_node_id(idx[x])}" to="off_end_{k}" '
                   f'numLanes="1" speed="{hw.speed_limit:.3f}" priority="1"/>')
    edg.append("</edges>")
    con = ["<connections>"]
    for i in range(1, len(xs) - 1):
        x = xs[i]
        for q in range(hw.lanes):  # lane q continues into lane q
            con.append(f'  <connection from="main_{i - 1}" to="main_{i}" fromLane="{q}" '
                       f'toLane="{q}"/>')
        if x in hw.on_ramps:
            con.append(f'  <connection from="on_{hw.on_ramps.index(x)}" to="main_{i}" '
                       'fromLane="0" toLane="0"/>')
        if x in hw.off_ramps:
            con.append(f'  <connection from="main_{i - 1}" to="off_{hw.off_ramps.index(x)}" '
                       'fromLane="0" toLane="0"/>')
    con.append("</connections>")
    return {"nod": "\n".join(nod) + "\n", "edg": "\n".join(edg) + "\n",
            "con": "\n".join(con) + "\n"}


def _netconvert(sumolib: ModuleType, directory: Path, texts: dict[str, str]) -> Path:
    prefix = directory / "highway"
    for ext, text in texts.items():
        (directory / f"highway.{ext}.xml").write_text(text, encoding="utf-8")
    net = directory / "highway.net.xml"
    cmd = [_binary(sumolib, "netconvert"),
           "--node-files", f"{prefix}.nod.xml", "--edge-files", f"{prefix}.edg.xml",
           "--connection-files", f"{prefix}.con.xml", "--output-file", str(net),
           "--no-turnarounds", "true", "--junctions.corner-detail", "0",
           "--default.junctions.radius", "0", "--geometry.remove", "false",
           "--offset.disable-normalization", "true", "--precision", "6",
           "--no-warnings", "true"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0 or not net.is_file():
        raise SumoError(f"netconvert failed (exit {proc.returncode}): "
                        f"{(proc.stderr or proc.stdout).strip()[-2000:]}")
    return net


def _edge_table(sumolib: ModuleType, net: Path) -> tuple[tuple[str, float, float], ...]:
    rows = []
    for e in sumolib.net.readNet(str(net)).getEdges():
        if e.getID().startswith("main_"):
            shape = e.getLanes()[0].getShape()
            rows.append((e.getID(), float(shape[0][0]), float(shape[-1][0])))
    return tuple(sorted(rows, key=lambda r: r[1]))


def build_network(highway: Highway, directory: str | Path, *,
                  sumolib: ModuleType | None = None) -> SumoNetwork:
    """Build (or reuse) the SUMO network of ``highway`` in ``directory``.

    Two ``netconvert`` passes: the first measures how far each on-ramp junction cuts
    the downstream main-line edge back, the second shifts each on-ramp node upstream by
    that much, so the edge starts exactly at the ramp position. The result is cached in
    ``directory`` under a hash of the geometry and the SUMO version.

    Parameters
    ----------
    highway : Highway
    directory : str or Path
        Where the plain XML and ``highway.net.xml`` go (created if needed).
    sumolib : module, optional
        ``sumolib`` (imported if omitted).

    Returns
    -------
    SumoNetwork

    Raises
    ------
    SumoError
        If SUMO is missing or ``netconvert`` fails, or an entry edge does not start where
        it should after the second pass.
    """
    if sumolib is None:
        _, sumolib, _ = import_sumo("libsumo" if _module_exists("libsumo") else "traci")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha256(repr((highway, _sumo_version(sumolib))).encode()).hexdigest()[:16]
    stamp = directory / "highway.key"
    net = directory / "highway.net.xml"
    if stamp.is_file() and stamp.read_text().strip() == key and net.is_file():
        return SumoNetwork(net, _edge_table(sumolib, net), highway)
    net = _netconvert(sumolib, directory, _plain_xml(highway, {}))
    table = _edge_table(sumolib, net)
    xs = highway.nodes
    shift = {}
    for x in highway.on_ramps:
        i = xs.index(x)
        start = table[i][1]
        shift[x] = x - start  # move the merge node upstream by the junction cut
    net = _netconvert(sumolib, directory, _plain_xml(highway, shift))
    table = _edge_table(sumolib, net)
    for x in (0.0, *highway.on_ramps):
        start = table[xs.index(x)][1]
        if abs(start - x) > 1e-3:
            raise SumoError(f"main-line edge at the entry x={x:g} m starts at {start:.4f} m "
                            "after the second netconvert pass (expected exactly x)")
    if abs(table[-1][2] - highway.road_length) > 1e-3:
        raise SumoError(f"main line ends at {table[-1][2]:.4f} m, not at road_length="
                        f"{highway.road_length:g} m")
    stamp.write_text(key)
    return SumoNetwork(net, table, highway)

