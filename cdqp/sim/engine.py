"""Run a scenario: the Python driver around the compiled fleet step.

:func:`simulate` draws the candidates (:func:`~cdqp.sim.scenario.draw_candidates`),
allocates the kernel's arrays and runs :func:`cdqp.sim._kernel.run_chunk` chunk by
chunk (a progress bar can follow), flushing the event and trajectory buffers when they
fill and growing the vehicle arrays if the road holds more vehicles than foreseen. With
``backend="closed_form"`` no Python runs per vehicle or per step inside a chunk. Any
other backend routes each decision through :meth:`cdqp.Controller.solve` (Python, front
to back so the communicated predecessor model holds) — slow but correct; the
bookkeeping and motion stay compiled and identical.

With ``scenario.nominal == "idm"`` every vehicle's nominal acceleration is the
Intelligent Driver Model's, filtered by cdqp (:func:`cdqp.kernel.decide_filter`, or
:meth:`cdqp.Controller.filter` on the Python path), and :func:`simulate` also runs the
paper's controller on the same candidates (``SimResult.reference``) for the summary's
comparison.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import kernel as K
from .._infra.interpreted import ENGINES, compiled_semantics
from ..params import FORMS, LEADER_POLICIES, PREDECESSOR_MODELS
from . import _kernel as SK
from . import _lanes as LK
from .scenario import ENTRY_RULES, NOMINALS, Candidates, Scenario, draw_candidates

if TYPE_CHECKING:
    from ..controller import Controller

__all__ = ["AUTO_INTERPRET_S", "ENGINES", "SimResult", "simulate"]


@dataclass(frozen=True)
class SimResult:
    """Everything a run produced, as arrays (see :mod:`cdqp.sim.output` for the files).

    Attributes
    ----------
    scenario : Scenario
    seed : int or None
    candidates : Candidates
    records : dict of str -> ndarray, or None
        Trajectory rows (``t, vehicle_id, position, speed, accel, accel_applied, gap,
        safety_value, role, platoon_id, status, active, dropped, conditions,
        in_platoon``, and ``a_nominal`` [m/s^2] with the IDM nominal driver) when
        recording was on.
    events : dict of str -> ndarray
        ``time, vehicle_id, kind, value, detail`` (codes; names in
        :data:`cdqp.sim._kernel.EVENT_NAMES`).
    vehicles : dict of str -> ndarray
        Per-candidate statistics (``state``, ``entry_time``, ``exit_time``,
        ``deadline``, ``energy``, ``energy_baseline``, ``platoon_time``, ``min_gap``,
        ``time_on_road``, ``distance``, ``deadline_missed``, ``discard_reason``; with
        the IDM nominal driver also ``nominal_modified_steps``).
    counters : dict of str -> int
    activity : dict of str -> dict
        Counts of vehicle-steps per active row, dropped row, condition and status.
    platoon_size_hist : ndarray of int64
        ``hist[s]``: platoon-steps with a platoon of ``s`` vehicles (last bin: ``>=``).
    totals : dict of str -> float
        Run-wide minimum gaps, bound excesses, energies, vehicle-time, platoon time.
    final_t : float
        Time at the end of the run [s].
    wall_time, sim_time : float
        Total wall time of :func:`simulate` and the part spent stepping [s]
        (excludes compilation/cache loading, drawing and result assembly).
    info : dict
        ``sim_cpu_time``: CPU time of the stepping [s] (less sensitive to a loaded
        machine than ``sim_time``).
    reference : SimResult or None
        With the IDM nominal driver: the paper's controller on the same candidates and
        seed (recording off), for the comparison in the summary.
    vehicle_steps : int
        Vehicle-steps simulated (vehicles on the road summed over the steps).
    """

    scenario: Scenario
    seed: int | None
    candidates: Candidates
    records: dict[str, np.ndarray] | None
    events: dict[str, np.ndarray]
    vehicles: dict[str, np.ndarray]
    counters: dict[str, int]
    activity: dict[str, dict[str, int]]
    platoon_size_hist: np.ndarray
    totals: dict[str, float]
    final_t: float
    wall_time: float
    sim_time: float
    vehicle_steps: int = 0
    info: dict[str, Any] = field(default_factory=dict)
    reference: SimResult | None = None

    #: the tables :meth:`to_arrow` gives (the run's parquet files)
    TABLES = ("trajectories", "vehicles", "events")

    def to_arrow(self, table: str = "trajectories"):
        """One of the run's tables as a ``pyarrow.Table``: ``"trajectories"`` (None when
        recording was off), ``"vehicles"`` or ``"events"`` — the contents of the
        parquet files :func:`cdqp.sim.write_run` writes."""
        from . import output

        makers = {"trajectories": output.trajectories_table,
                  "vehicles": output.vehicles_table, "events": output.events_table}
        if table not in makers:
            from ..errors import ParameterError

            raise ParameterError("table", table, f"must be one of {list(self.TABLES)}")
        return makers[table](self)

    def to_pandas(self, table: str = "trajectories"):
        """:meth:`to_arrow` as a ``pandas.DataFrame`` (needs pandas)."""
        t = self.to_arrow(table)
        return None if t is None else t.to_pandas()


def _config(sc: Scenario, record_every: int, seed: int = 0) -> SK.SimConfig:
    """The compiled simulator's configuration: the controller's packed kernel settings
    (:func:`cdqp.kernel.make_settings`, as :class:`cdqp.Controller` builds them) and the
    scenario's own numbers (``seed``: of the simulated imperfections)."""
    p = sc.params
    settings = K.make_settings(p, sc.drag, FORMS.index(sc.form),
                               PREDECESSOR_MODELS.index(sc.predecessor),
                               LEADER_POLICIES.index(sc.leader_policy))
    idm = sc.idm
    assert idm.v0 is not None  # set by Scenario.__post_init__
    return SK.SimConfig(
        settings, float(p.vehicle_length), float(sc.drag.k), float(sc.platoon_gap),
        float(sc.platoon_speed_tol), float(idm.v0), float(idm.T), float(idm.a),
        float(idm.b), float(idm.s0), float(idm.exponent), int(record_every),
        int(sc.n_steps), NOMINALS.index(sc.nominal), _task_bits(sc.filter_tasks),
        *_imperfections(sc, seed), entry_rule=ENTRY_RULES.index(sc.entry_rule))


def _imperfections(sc: Scenario, seed: int) -> tuple[bool, bool, tuple, float, int,
                                                     bool, int, int]:
    """The :class:`~cdqp.sim._kernel.SimConfig` fields of ``sc.uncertainty``."""
    from .imperfections import ERROR_MODES

    unc = sc.uncertainty
    u = unc.bounds.packed_at(sc.params.dt)
    # a delay longer than the run is a lost message: never more slots than periods
    slots = min(math.ceil(unc.comm_delay / sc.params.dt), sc.n_steps) + 2
    return (bool(unc.active), unc.controller == "robust", u, float(unc.loss),
            ERROR_MODES.index(unc.errors), unc.delays == "longest",
            int(seed) % (1 << 62), int(slots) if unc.active else 1)


def _rows_vf(c: SK.SimConfig) -> int:
    """Rows of the vehicle float array (more with imperfections: ``SK.AACT`` on)."""
    return SK.MSG0 + SK.NMSG * c.msg_slots if c.imperfect else SK.NVF


def _task_bits(tasks: str | tuple[str, ...]) -> int:
    """The :func:`cdqp.kernel.decide_filter` task bits of ``Scenario.filter_tasks``."""
    from ..controller import task_code

    return task_code(tasks)


class _Buffers:
    """Growable event and trajectory buffers, flushed into Python lists."""

    def __init__(self, n_ev: int, n_rec: int, n_ri: int = SK.NRI) -> None:
        self.n_ri = n_ri  # int record rows (more on a road with lanes)
        self.ev_f = np.zeros((2, n_ev))
        self.ev_i = np.zeros((3, n_ev), np.int64)
        self.rec_f = np.zeros((SK.NRF, n_rec))
        self.rec_i = np.zeros((n_ri, n_rec), np.int32)
        self.bufn = np.zeros(2, np.int64)
        self.ev_parts: list[tuple[np.ndarray, np.ndarray]] = []
        self.rec_parts: list[tuple[np.ndarray, np.ndarray]] = []

    def flush(self, need: int | None = None) -> None:
        nr, ne = int(self.bufn[0]), int(self.bufn[1])
        if nr:
            self.rec_parts.append((self.rec_f[:, :nr].copy(), self.rec_i[:, :nr].copy()))
        if ne:
            self.ev_parts.append((self.ev_f[:, :ne].copy(), self.ev_i[:, :ne].copy()))
        self.bufn[:] = 0
        if need == SK.NEED_EVENTS and ne == 0:  # one step needs more than the buffer
            m = 2 * self.ev_f.shape[1]
            self.ev_f = np.zeros((2, m))
            self.ev_i = np.zeros((3, m), np.int64)
        if need == SK.NEED_RECORDS and nr == 0:
            m = 2 * self.rec_f.shape[1]
            self.rec_f = np.zeros((SK.NRF, m))
            self.rec_i = np.zeros((self.n_ri, m), np.int32)

    def events(self) -> tuple[np.ndarray, np.ndarray]:
        self.flush()
        if not self.ev_parts:
            return np.zeros((2, 0)), np.zeros((3, 0), np.int64)
        return (np.concatenate([a for a, _ in self.ev_parts], axis=1),
                np.concatenate([b for _, b in self.ev_parts], axis=1))

    def records(self) -> tuple[np.ndarray, np.ndarray]:
        self.flush()
        if not self.rec_parts:
            return np.zeros((SK.NRF, 0)), np.zeros((self.n_ri, 0), np.int32)
        if len(self.rec_parts) > 1:  # joined once (the lanes' columns read them again)
            self.rec_parts = [(np.concatenate([a for a, _ in self.rec_parts], axis=1),
                               np.concatenate([b for _, b in self.rec_parts], axis=1))]
        return self.rec_parts[0]


def simulate(scenario: Scenario, seed: int | np.random.Generator = 0, *,
             record_every: int = 1, progress: bool = False, chunk_steps: int = 100,
             candidates: Candidates | None = None,
             python_decisions: bool | None = None,
             compare: bool | None = None,
             compile_notice: bool | None = None, engine: str = "auto") -> SimResult:
    """Simulate ``scenario`` (paper §IV) and return everything it produced.

    Parameters
    ----------
    scenario : Scenario
    seed : int or numpy.random.Generator
        Passed to :func:`~cdqp.sim.scenario.draw_candidates` (the only randomness).
    record_every : int
        Record trajectory rows every ``k`` control periods (1: every period; 0: off —
        summaries are still complete, they are accumulated inside the kernel).
    progress : bool
        Show a tqdm progress bar.
    chunk_steps : int
        Control periods per compiled call (granularity of the progress bar).
    candidates : Candidates, optional
        Use these instead of drawing them (e.g. hand-made traffic in tests).
    python_decisions : bool, optional
        Force (True) or forbid (False) the Python decision path; default: used exactly
        when ``scenario.backend != "closed_form"``.
    compare : bool, optional
        Also run the paper's controller (``nominal="paper"``) on the same candidates,
        recording off, into ``SimResult.reference``; default: exactly when
        ``scenario.nominal != "paper"``. Its time is in neither ``wall_time`` nor
        ``sim_time`` (``info["reference_wall_time"]``).
    compile_notice : bool, optional
        Say on stderr when the simulator compiles (a first run, or the first after the
        kernel changed), with the seconds elapsed; default: as ``progress``.
    engine : {"auto", "compiled", "interpreted"}
        How the fleet step runs (:data:`ENGINES`; docs/simulator.md, "Engines"), the
        results the same bit for bit: ``"compiled"`` the numba kernel (compiled on the
        first run, 20-40 s, then loaded from numba's cache); ``"interpreted"`` the same
        functions as plain Python (about 40 000 vehicle-steps/s, nothing compiled);
        ``"auto"`` (default) the compiled kernel when it is compiled or cached
        already, else interpreted while the time this process has spent interpreting
        plus the rest of the run, projected, stays under :data:`AUTO_INTERPRET_S` —
        past that (or where Python's arithmetic raises and compiled code would not) it
        compiles and goes on compiled; with a QP backend it never compiles to switch.
        ``SimResult.info["engine"]`` says which ran.

    Returns
    -------
    SimResult
    """
    wall0 = time.perf_counter()
    from ..errors import CdqpError, ConfigError

    if not isinstance(engine, str) or engine not in ENGINES:
        raise ConfigError("engine", engine, f"must be one of {', '.join(ENGINES)}")
    if not isinstance(scenario, Scenario):
        raise ConfigError("scenario", type(scenario).__name__,
                          "must be a Scenario (cdqp.sim.load_scenario builds one)")
    from .scenario import check_simulated_standstill

    check_simulated_standstill(scenario)
    if (isinstance(record_every, bool | np.bool_)
            or not isinstance(record_every, int | np.integer)
            or not 0 <= record_every <= 2**31):
        raise ConfigError("record_every", record_every,
                          "must be a whole number of periods in [0, 2^31] (0: off)")
    record_every = int(record_every)
    if scenario.form == "continuous":
        import warnings

        from ..errors import ContinuousFormWarning

        warnings.warn(f"form='continuous' at dt={scenario.params.dt} s: the paper's "
                      "Definition 1 applied once per period does not keep gap >= delta "
                      "between samples (docs/derivation.md §2.1); use form='sampled' for "
                      "the guarantee", ContinuousFormWarning, stacklevel=2)
    if candidates is None:
        candidates = draw_candidates(scenario, seed)
    use_python = (scenario.backend != "closed_form" if python_decisions is None
                  else bool(python_decisions))
    lanes = scenario.lanes > 1
    if lanes and use_python:
        raise ConfigError("python_decisions", python_decisions, "a road with lanes > 1 "
                          "runs with the compiled closed form only")
    p = scenario.params
    n_steps = scenario.n_steps
    cand = candidates.as_matrix()
    m = len(candidates)
    n_init = int(np.count_nonzero(candidates.initial))
    cap = max(16, min(m, math.ceil(scenario.road_length / (p.delta + p.vehicle_length))
                      + 8))
    if scenario.uncertainty.active and use_python:
        raise ConfigError("backend", scenario.backend,
                          "imperfections ([uncertainty]) are simulated with the compiled "
                          "closed form only (backend = 'closed_form')")
    seed_int = int(seed) if isinstance(seed, int | np.integer) else (
        int(np.random.default_rng(seed).integers(1 << 62))
        if scenario.uncertainty.active else 0)
    c = _config(scenario, record_every, seed_int)
    vf = np.zeros((LK.NVF_LANES if lanes else _rows_vf(c), cap))
    vi = np.zeros((SK.NVI, cap), np.int64)
    sf = np.zeros((SK.NSF, m))
    sf[SK.EXIT_T] = np.nan
    sf[SK.ENTRY_T] = np.nan
    sf[SK.DEADLINE_T] = np.nan
    sf[SK.MIN_GAP] = np.inf
    si = np.zeros((SK.NSI, m), np.int64)
    cnt = np.zeros(SK.N_CNT, np.int64)
    gl = np.zeros(SK.NG)
    gl[SK.G_MIN_GAP] = np.inf
    gl[SK.G_MIN_GAP_BETWEEN] = np.inf
    if record_every:
        rows = (n_steps // record_every + 1) * max(1, min(cap, 4 * (m + 1)))
        n_rec = int(min(max(rows, 1024), 1 << 16))  # grows by flushing when full
    else:
        n_rec = 1
    if lanes:
        lc, exits = _lane_config(scenario)
        lcn = np.zeros(LK.N_LC, np.int64)
        ls = np.zeros((LK.NLS, m), np.int64)
        ls[LK.LS_EXIT_LANE] = -1
        ls[LK.LS_EXIT_AT] = -1
        buf = _Buffers(LK.EVENTS_PER_VEHICLE_STEP * (cap + n_init) + 2 * m + 1024, n_rec,
                       LK.NRI_LANES)
    else:
        buf = _Buffers(SK.EVENTS_PER_VEHICLE_STEP * (cap + n_init) + 2 * m + 1024, n_rec)
    xf, xi = SK.empty_external()
    ctl = None
    if use_python:
        from ..controller import Controller

        ctl = Controller(p, scenario.drag, form=scenario.form,
                         predecessor=scenario.predecessor,
                         leader_policy=scenario.leader_policy, backend=scenario.backend)
    notice = progress if compile_notice is None else compile_notice
    # the kernel the run starts with (the compiled one compiled / loaded from the cache
    # here, outside the timed region)
    entry = LK.run_chunk_lanes if lanes else SK.run_chunk
    family = "lanes" if lanes else "one_lane"
    # (a QP backend's run is the backend's solves: compiling the bookkeeping around them
    # saves little, so auto compiles it only when that is free, i.e. cached)
    ran = ("compiled" if engine == "compiled" or (engine == "auto" and (
        _compiled_ready(entry) or (not use_python
                                   and _INTERPRETED_S[family] >= AUTO_INTERPRET_S)))
        else "interpreted")
    interpreted = ran == "interpreted"
    sk, lk = _interpreted_kernels() if interpreted else (SK, LK)
    switched_at = -1

    def warm(k: int) -> None:
        """Compile (or load) the kernel this run uses, before step ``k``."""
        with _compile_notice(notice and not _kernel_cached(entry)):
            if lanes:  # (a call of no steps)
                LK.run_chunk_lanes(k, k, vf, vi, sf, si, cnt, gl, c, lc, cand, buf.ev_f,
                                   buf.ev_i, buf.rec_f, buf.rec_i, buf.bufn, lcn, ls,
                                   exits)
            else:
                SK.run_chunk(k, k, vf, vi, sf, si, cnt, gl, c, cand, buf.ev_f, buf.ev_i,
                             buf.rec_f, buf.rec_i, buf.bufn, xf, xi)

    def chunk(k: int, k1: int) -> tuple[int, int]:
        """Periods ``k .. k1 - 1`` with the engine of the moment."""
        if use_python:
            assert ctl is not None  # built above exactly when use_python
            return _python_chunk(ctl, k, k1, vf, vi, sf, si, cnt, gl, c, cand, buf,
                                 scenario, sk)
        with _semantics(interpreted):
            if lanes:
                return lk.run_chunk_lanes(k, k1, vf, vi, sf, si, cnt, gl, c, lc, cand,
                                          buf.ev_f, buf.ev_i, buf.rec_f, buf.rec_i,
                                          buf.bufn, lcn, ls, exits)
            return sk.run_chunk(k, k1, vf, vi, sf, si, cnt, gl, c, cand, buf.ev_f,
                                buf.ev_i, buf.rec_f, buf.rec_i, buf.bufn, xf, xi)

    if not interpreted:
        warm(0)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, unit="step", desc=f"simulate {scenario.name}",
                   leave=False, mininterval=0.5)
    sim_time = 0.0
    sim_cpu = 0.0
    k = 0
    while k < n_steps:
        k1 = min(n_steps, k + chunk_steps)
        t0 = time.perf_counter()
        c0 = time.process_time()
        raised = False
        if not interpreted:
            k_next, reason = chunk(k, k1)
        else:
            # what the chunk may change, to run it again compiled if Python's arithmetic
            # raises where the compiled code carries on with inf or NaN
            state = [vf, vi, sf, si, cnt, gl, buf.bufn, *((lcn, ls) if lanes else ())]
            saved = [a.copy() for a in state]
            try:
                k_next, reason = chunk(k, k1)
            except _PYTHON_ARITHMETIC as exc:
                if isinstance(exc, CdqpError):  # (cdqp's own, e.g. a state's check)
                    raise
                if engine == "interpreted":
                    raise ConfigError(
                        "engine", engine, f"Python's arithmetic raised "
                        f"{type(exc).__name__} ({exc}) in the periods from t = "
                        f"{k * p.dt:g} s on, where compiled code carries on with IEEE "
                        "inf/NaN: run this scenario with engine='compiled' (or 'auto', "
                        "which does so by itself)") from exc
                for arr, copy in zip(state, saved, strict=True):
                    arr[...] = copy  # (the chunk's partial effects undone)
                raised = True  # (the chunk again, compiled, below)
                k_next, reason = k, SK.OK
        sim_time += time.perf_counter() - t0
        sim_cpu += time.process_time() - c0
        if interpreted and engine == "auto" and (raised or (
                not use_python and k_next < n_steps
                and _INTERPRETED_S[family] + sim_time
                + _projected_rest(sim_time, int(cnt[SK.C_VSTEPS]), int(cnt[SK.C_N]),
                                  n_steps - int(k_next)) > AUTO_INTERPRET_S)):
            # the rest compiled: same arrays, same results
            if not use_python:
                _INTERPRETED_S[family] += sim_time
            warm(int(k_next))
            interpreted = False
            sk, lk = SK, LK
            switched_at = int(k_next)
            if raised:
                continue
        if bar is not None:
            bar.update(k_next - k)
        k = int(k_next)
        if reason == SK.NEED_VEHICLES:
            new = 2 * vf.shape[1]
            vf = np.concatenate([vf, np.zeros((vf.shape[0], new - vf.shape[1]))], axis=1)
            vi = np.concatenate([vi, np.zeros((SK.NVI, new - vi.shape[1]), np.int64)],
                                axis=1)
        elif reason in (SK.NEED_RECORDS, SK.NEED_EVENTS):
            buf.flush(int(reason))
    if bar is not None:
        bar.close()
    if interpreted and not use_python:  # (a QP backend's solves are not the kernel's)
        _INTERPRETED_S[family] += sim_time
    # exits during the last period
    with _semantics(interpreted):
        if lanes:
            lk.remove_exited_lanes(n_steps * p.dt, vf, vi, sf, si, cnt, buf.ev_f,
                                   buf.ev_i, buf.bufn, ls)
        else:
            sk.remove_exited(n_steps * p.dt, vf, vi, sf, si, cnt, buf.ev_f, buf.ev_i,
                             buf.bufn)
        sk.flush_on_road(vf, vi, sf, cnt)
    final_t = n_steps * p.dt
    result = _assemble(scenario, seed, candidates, buf, sf, si, cnt, gl, record_every,
                       final_t, wall0, sim_time, vf, vi, sim_cpu)
    result = dataclasses.replace(result, info={
        **result.info, "engine": ran if switched_at < 0 else "interpreted, then compiled",
        "engine_switch_step": switched_at})
    if lanes:
        result = _with_lanes(result, buf, lcn, ls, exits)
    if compare is None:  # (the paper's controller needs v_min > 0: its deadline draw)
        compare = scenario.nominal != "paper" and scenario.params.v_min > 0
    if compare:
        w0 = time.perf_counter()
        ref = simulate(scenario.replace(nominal="paper"), seed, record_every=0,
                       chunk_steps=chunk_steps, candidates=candidates,
                       python_decisions=python_decisions, compare=False, engine=engine,
                       compile_notice=compile_notice)
        info = {**result.info, "reference_wall_time": time.perf_counter() - w0}
        result = dataclasses.replace(result, reference=ref, info=info)
    return result


def _lane_config(sc: Scenario) -> tuple[LK.LaneConfig, np.ndarray]:
    """The compiled multi-lane step's configuration and the exits (off-ramps, then the
    road end) a vehicle that missed one heads for next."""
    lcp = sc.lane_change
    dt = sc.params.dt
    # T_lc as whole periods (Scenario checked it is one, to 1e-6 of a period)
    lc = LK.LaneConfig(int(sc.lanes), round(lcp.duration / dt) * dt, float(lcp.politeness),
                       float(lcp.threshold), bool(lcp.keep_right), float(lcp.cooldown),
                       float(lcp.exit_lookahead), max(1, round(lcp.check_every / dt)),
                       bool(sc.include_start), float(sc.road_length))
    return lc, np.asarray([*sc.off_ramps, sc.road_length], float)


def _with_lanes(result: SimResult, buf: _Buffers, lcn: np.ndarray, ls: np.ndarray,
                exits: np.ndarray) -> SimResult:
    """``result`` with the lane columns of the records, the per-candidate lane data and
    the lane counters (``info["lanes"]``)."""
    records = result.records
    if records is not None:
        _rf, ri = buf.records()
        records = {**records, "lane": ri[LK.RI_LANE].astype(np.int64),
                   "lane_from": ri[LK.RI_LCFROM].astype(np.int64)}
    at = ls[LK.LS_EXIT_AT]
    vehicles = {**result.vehicles, "lane_changes": ls[LK.LS_CHANGES].copy(),
                "missed_exits": ls[LK.LS_MISSED].copy(),
                "exit_lane": ls[LK.LS_EXIT_LANE].copy(),
                # where it left: its exit, or after a missed one a later exit (NaN: on
                # the road at the end, or never entered)
                "exit_position_actual": np.where(at >= 0, exits[np.maximum(at, 0)],
                                                 np.nan)}
    from .lane_output import lane_info

    lanes = lane_info(lcn, result.scenario.lanes)
    return dataclasses.replace(result, records=records, vehicles=vehicles,
                               info={**result.info, "lanes": lanes})


#: ``engine="auto"`` interprets while the time this process has spent interpreting the
#: kernel, plus the rest of the run interpreted as projected, stays under this [s]; a
#: compile costs 20-40 s once (docs/simulator.md, "Engines")
AUTO_INTERPRET_S = 10.0
#: seconds this process has spent stepping interpreted, per kernel (``engine="auto"``)
_INTERPRETED_S = {"one_lane": 0.0, "lanes": 0.0}


def _interpreted_kernels() -> tuple[Any, Any]:
    """The interpreted twins of :mod:`cdqp.sim._kernel` and :mod:`cdqp.sim._lanes`
    (:func:`cdqp._infra.interpreted.twin`)."""
    from .._infra.interpreted import twin

    t = twin(SK.__name__, LK.__name__)
    return t[SK.__name__], t[LK.__name__]


#: what Python's float arithmetic raises where numba's compiled code goes on with IEEE
#: inf or NaN (``math.exp`` overflow, ``float ** float`` overflow, ``math.sqrt`` or
#: ``math.log`` of a negative, numpy's division by zero under ``compiled_semantics``)
_PYTHON_ARITHMETIC = (OverflowError, ValueError, FloatingPointError, ZeroDivisionError)


def _semantics(interpreted: bool) -> Any:
    """:func:`cdqp._infra.interpreted.compiled_semantics` around interpreted kernel
    calls (a no-op context around compiled ones)."""
    return compiled_semantics() if interpreted else nullcontext()


def _compiled_ready(dispatcher: Any) -> bool:
    """Whether ``dispatcher`` is compiled in this process or cached on disk."""
    return bool(getattr(dispatcher, "signatures", None)) or _kernel_cached(dispatcher)


def _projected_rest(spent_s: float, vehicle_steps: int, on_road: int,
                    steps_left: int) -> float:
    """Seconds the rest of a run would take interpreted [s]: the vehicle-steps per
    second so far, the vehicles on the road now for every step left."""
    if vehicle_steps <= 0 or spent_s <= 0.0:
        return 0.0
    return spent_s / vehicle_steps * max(on_road, 1) * steps_left


def _kernel_cached(dispatcher: Any) -> bool:
    """Whether numba's on-disk cache holds ``dispatcher`` for this source and machine.

    numba keeps an index per function (its name and first line); the index is stale when
    the source file changed since (numba then compiles again and overwrites it), and an
    entry is only loaded when its bytecode hash and target match. A first run, or one
    after an upgrade that changed the kernel's source, has no usable entry: not cached.
    """
    try:
        cache = dispatcher._cache
        index = cache._cache_file._load_index()  # {} if absent, stale or another numba
        want = cache._index_key(None, dispatcher.targetctx.codegen())[1:]
    except AttributeError:  # a numba without these internals: say nothing
        return True
    except Exception:  # an unreadable index: numba compiles again
        return False
    return any(key[1:] == want for key in index)


@contextmanager
def _compile_notice(show: bool) -> Iterator[None]:
    """One line on stderr while the simulator compiles (first run only), with the
    seconds elapsed updated in place, and the time it took at the end."""
    if not show:
        yield
        return
    import sys
    import threading

    t0 = time.perf_counter()
    done = threading.Event()
    msg = "compiling the simulator (first run only; cached for the next runs)"

    def tick() -> None:
        while not done.wait(1.0):
            print(f"\r{msg} ... {time.perf_counter() - t0:4.0f} s", end="",
                  file=sys.stderr, flush=True)

    print(f"{msg} ...", end="", file=sys.stderr, flush=True)
    th = threading.Thread(target=tick, daemon=True)
    th.start()
    try:
        yield
    finally:
        done.set()
        th.join()
        print(f"\r{msg}: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr,
              flush=True)


def _python_chunk(ctl: Controller, k0: int, k1: int, vf: np.ndarray, vi: np.ndarray,
                  sf: np.ndarray, si: np.ndarray, cnt: np.ndarray, gl: np.ndarray,
                  c: SK.SimConfig, cand: np.ndarray, buf: _Buffers,
                  scenario: Scenario, sk: Any = SK) -> tuple[int, int]:
    """The decision step in Python through ``ctl.solve`` (any backend); the
    bookkeeping and motion by ``sk`` (:mod:`cdqp.sim._kernel` or its interpreted
    twin)."""
    from ..state import VehicleState

    idm_accel = sk.idm_accel  # (the compiled one, or the interpreted twin's)

    communicated = scenario.predecessor == "communicated"
    idm = scenario.nominal == "idm"
    tasks = scenario.filter_tasks
    ip = scenario.idm
    row_bits = {name: 1 << j for j, name in enumerate(K.ROW_NAMES)}
    cond_bits = {name: 1 << j for j, name in enumerate(K.COND_NAMES)}
    L = scenario.params.vehicle_length
    for k in range(k0, k1):
        with _semantics(sk is not SK):
            reason = sk.capacity_check(k, vf, cnt, c, cand, buf.ev_f, buf.rec_f,
                                       buf.bufn)
            if reason != SK.OK:
                return k, reason
            sk.admit(k, vf, vi, sf, si, cnt, c, cand, buf.ev_f, buf.ev_i, buf.bufn)
        n = int(cnt[SK.C_N])
        t = k * scenario.params.dt
        xf = np.zeros((SK.NXF, max(n, 1)))
        xi = np.zeros((SK.NXI, max(n, 1)), np.int64)
        for i in range(n):
            kw: dict[str, Any] = {}
            if i > 0:
                kw = {"gap": float(vf[SK.P, i - 1] - L - vf[SK.P, i]),
                      "v_ahead": float(vf[SK.V, i - 1])}
                if communicated:
                    kw["a_ahead"] = float(xf[SK.X_A, i - 1])
            state = VehicleState(
                v=float(vf[SK.V, i]), position=float(vf[SK.P, i]),
                exit_position=float(vf[SK.S, i]), deadline=float(vf[SK.TF, i]), t=t,
                deadline_relaxed=bool(vi[SK.RELAXED, i]), **kw)
            if idm:
                nominal = float(idm_accel(state.v, i > 0, kw.get("gap", 0.0),
                                          kw.get("v_ahead", 0.0), ip.v0, ip.T, ip.a, ip.b,
                                          ip.s0, ip.exponent))
                xf[SK.X_NOM, i] = nominal
                r = ctl.filter(state, nominal, tasks=tasks)
            else:
                r = ctl.solve(state)
            xf[SK.X_A, i] = r.accel
            xf[SK.X_G, i] = r.safety_value
            xi[SK.XI_STATUS, i] = K.STATUS_NAMES.index(r.status)
            xi[SK.XI_ROLE, i] = K.ROLE_NAMES.index(r.role)
            xi[SK.XI_ACT, i] = sum(row_bits[x] for x in r.active)
            xi[SK.XI_DROP, i] = sum(row_bits[x] for x in r.dropped)
            xi[SK.XI_COND, i] = sum(cond_bits[x] for x in r.conditions)
            xi[SK.XI_REL, i] = int(r.deadline_relaxed)
        with _semantics(sk is not SK):
            sk.step_pass(k, vf, vi, sf, si, cnt, gl, c, buf.ev_f, buf.ev_i, buf.rec_f,
                         buf.rec_i, buf.bufn, xf, xi, True)
    return k1, SK.OK


def _assemble(scenario: Scenario, seed: int | np.random.Generator, candidates: Candidates,
              buf: _Buffers, sf: np.ndarray, si: np.ndarray, cnt: np.ndarray, gl: np.ndarray,
              record_every: int, final_t: float, wall0: float, sim_time: float,
              vf: np.ndarray, vi: np.ndarray, sim_cpu: float) -> SimResult:
    ev_f, ev_i = buf.events()
    order = np.argsort(ev_f[0], kind="stable")
    events = {"time": ev_f[0][order], "vehicle_id": ev_i[0][order],
              "kind": ev_i[1][order], "value": ev_f[1][order], "detail": ev_i[2][order]}
    records = None
    if record_every:
        rf, ri = buf.records()
        records = {"t": rf[SK.R_T], "vehicle_id": ri[SK.RI_VID].astype(np.int64),
                   "position": rf[SK.R_P], "speed": rf[SK.R_V], "accel": rf[SK.R_A],
                   "accel_applied": rf[SK.R_AAPP], "gap": rf[SK.R_GAP],
                   "safety_value": rf[SK.R_G], "role": ri[SK.RI_ROLE],
                   "platoon_id": ri[SK.RI_PID], "status": ri[SK.RI_STATUS],
                   "active": ri[SK.RI_ACT], "dropped": ri[SK.RI_DROP],
                   "conditions": ri[SK.RI_COND], "in_platoon": ri[SK.RI_INPL] != 0}
        if scenario.nominal != "paper":
            records["a_nominal"] = rf[SK.R_ANOM]
        if scenario.uncertainty.record_measured:
            records.update({"gap_measured": rf[SK.R_GM], "speed_measured": rf[SK.R_VM],
                            "speed_ahead_measured": rf[SK.R_VAM],
                            "a_ahead_age": rf[SK.R_AGE]})
    vehicles = {name: sf[j].copy() for j, name in enumerate(SK.SF_NAMES)
                if j != SK.ENTRY_V}
    if scenario.entry_rule != "draw":  # (the draw rule's keep their columns)
        admitted = (si[SK.STATE] == SK.ON_ROAD) | (si[SK.STATE] == SK.EXITED)
        vehicles["entry_speed"] = np.where(admitted, sf[SK.ENTRY_V], np.nan)
    vehicles["state"] = si[SK.STATE].copy()
    vehicles["deadline_missed"] = si[SK.MISSED] != 0
    vehicles["discard_reason"] = si[SK.REASON].copy()
    if scenario.nominal != "paper":
        vehicles["nominal_modified_steps"] = si[SK.NOM_MOD].copy()
    on_road = vehicles["state"] == SK.ON_ROAD
    vehicles["late_on_road"] = on_road & (vehicles["deadline"] < final_t)
    counters = {name: int(cnt[j]) for j, name in enumerate(SK.COUNTER_NAMES)}

    def per_bit(offset: int, names: tuple[str, ...]) -> dict[str, int]:
        size = 1 << len(names)
        h = cnt[offset:offset + size]
        m = np.arange(size)
        return {nm: int(h[(m >> j) & 1 == 1].sum()) for j, nm in enumerate(names)}

    activity = {
        "active": per_bit(SK.O_ACTM, K.ROW_NAMES),
        "dropped": per_bit(SK.O_DROPM, K.ROW_NAMES),
        "conditions": per_bit(SK.O_CONDM, K.COND_NAMES),
        "status": {nm: int(cnt[SK.O_STATUS + j]) for j, nm in enumerate(K.STATUS_NAMES)},
    }
    if scenario.nominal != "paper":
        activity["nominal_modified_active"] = per_bit(SK.O_MODM, K.ROW_NAMES)
    totals = {"min_gap_at_samples": float(gl[SK.G_MIN_GAP]),
              "min_gap_between_samples": float(gl[SK.G_MIN_GAP_BETWEEN]),
              "max_speed_above_v_max": float(gl[SK.G_V_OVER]),
              "max_speed_below_v_min": float(gl[SK.G_V_UNDER]),
              "max_accel_above_a_max": float(gl[SK.G_A_OVER]),
              "max_accel_below_a_min": float(gl[SK.G_A_UNDER]),
              "energy": float(gl[SK.G_ENERGY]), "energy_baseline": float(gl[SK.G_ENERGY_BASE]),
              "vehicle_time": float(gl[SK.G_VTIME]), "platoon_time": float(gl[SK.G_PTIME]),
              "nominal_abs_change": float(gl[SK.G_NOM_ABS]),
              "nominal_max_abs_change": float(gl[SK.G_NOM_MAX])}
    if scenario.uncertainty.active:
        n_m = float(gl[SK.G_MARGIN_N])
        totals["margin_held_mean"] = float(gl[SK.G_MARGIN]) / n_m if n_m else math.nan
    return SimResult(
        scenario=scenario, seed=seed if isinstance(seed, (int, np.integer)) else None,
        candidates=candidates, records=records, events=events, vehicles=vehicles,
        counters=counters, activity=activity,
        platoon_size_hist=cnt[SK.O_PHIST:SK.O_PHIST + SK.MAX_PLATOON + 1].copy(),
        totals=totals, final_t=final_t, wall_time=time.perf_counter() - wall0,
        sim_time=sim_time, vehicle_steps=int(cnt[SK.C_VSTEPS]),
        info={"sim_cpu_time": sim_cpu})
