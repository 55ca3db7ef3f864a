"""What a scenario is: the small protocol every scenario module implements.

Every scenario's per-case leaves (a pytree dataclass of ``(n,)`` arrays) hold at
least ``ego_v_mps`` (the ego's plan), ``freq_hz``, ``follow_accel_mps2``, ``one``
(ones: see ``engine.compute_once``) and ``stop_ok`` (the protocol: a model may end
the case early; replaced per sweep with ``dataclasses.replace``); the rest is the
scenario's own. Only the engine reads ``stop_ok``, and only for a model that
``stops_early``: a scenario's kernel must not, so that a model that never ends a case
early gives the same outcomes under every protocol (``api.sweeps`` runs it once).

A scenario owns its cases (columns, ranges, grids, the per-case leaves), the other
vehicles' motion, what the ego observes, when its loop ends, and its outputs (result
columns, JRC-FSM's file layout, crash-map panels). The engine
(:mod:`jaxcutin.engine`) owns everything shared. A new scenario is one module that
subclasses :class:`Scenario` and one ``register(...)`` line in
:mod:`jaxcutin.scenarios`.

Kernel methods (pure, scalars of one case; called inside the jitted scan):

``start(c, static) -> (ego_x0_m, world, n_lead, lead_xs)``
    the ego's first sample, the scenario's own state, and a lead-in phase (its
    length and per-index inputs; ``0, None`` for none). ``observe`` and ``advance``
    get ``lead`` None in the main phase; with ``one_loop_safe`` a small batch runs
    the lead-in's step at every index instead (``lead`` zeros past ``n_lead``).
``n_steps(static) -> int``
    loop indices of the whole scan (lead-in included).
``observe(c, carry, k, lead) -> Scene``
    what the model reads at index ``k`` and the step's masks.
``advance(c, carry, scene, hit, k, lead, model, v_next) -> (world, plan)``
    the scenario's state at ``k + 1``; ``plan`` is the ego's ``(x, v)`` where the
    model does not drive it, or None where the model always drives. ``v_next``: the
    ego's speed at ``k + 1`` as the step's control set it (where the model drives; the
    scenario run alone, :func:`~jaxcutin.engine.true_tracks`, passes the held speed).
``fold_surrogates(carry, scene, chk, keep) -> (cfs, pfs)``
    how FSM's PFS/CFS of this step enter the outputs.
``row(c, carry, new, scene, chk, base) -> dict``
    the trace row (``base`` holds the engine's columns).
``outcome(world) -> dict``
    the scenario's own outputs from its final state.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pandas as pd

# (low, high, low inclusive, high inclusive)
Range = tuple[float, float, bool, bool]


def check_columns(df: pd.DataFrame, ranges: Mapping, units: Mapping) -> pd.DataFrame:
    """Each column of ``ranges`` present, numeric, finite and in range; a float frame."""
    if not isinstance(df, pd.DataFrame):
        raise TypeError(f"cases must be a pandas DataFrame, got {type(df).__name__}")
    names = list(ranges)
    missing = [c for c in names if c not in df.columns]
    if missing:
        raise ValueError(
            f"cases is missing column(s) {missing}; it needs {names} "
            f"({', '.join(f'{n} in {units[n]}' for n in names)})"
        )
    if len(df) == 0:
        raise ValueError("cases is empty: give at least one row")
    out = pd.DataFrame(index=df.index)
    for name in names:
        col = pd.to_numeric(df[name], errors="coerce")
        bad = col.isna() & df[name].notna()
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise ValueError(f"{name} must be a number; row {row} has {df[name].iloc[row]!r}")
        values = col.to_numpy(dtype=np.float64)
        lo, hi, lo_in, hi_in = ranges[name]
        ok = np.isfinite(values)
        ok &= values >= lo if lo_in else values > lo
        ok &= values <= hi if hi_in else values < hi
        if not ok.all():
            row = int(np.flatnonzero(~ok)[0])
            interval = f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"
            raise ValueError(
                f"{name} must be finite and in {interval} {units[name]}; "
                f"row {row} has {float(values[row])!r}"
            )
        out[name] = values
    return out


class Scenario:
    """One scenario's cases, kernel parts and outputs (see the module docstring).

    Instances are compared by identity (they are static arguments of the compiled
    scan), so each module makes exactly one and registers it.
    """

    name: str = ""
    case_columns: tuple[str, ...] = ()
    ranges: Mapping[str, Range] = {}
    units: Mapping[str, str] = {}
    grids: tuple[str, ...] = ("grid",)  # the reference's grids ("low", "high" for cut-in)
    protocols: tuple[str, ...] = ("jrc",)
    measures_ttc: bool = False
    result_columns: tuple[str, ...] = ()
    # the result columns that only the crash severity and criticality measures fill
    # (:meth:`crash_only` leaves them unfolded; a Monte Carlo run without them drops them)
    measure_columns: tuple[str, ...] = ()
    horizon_steps: int = 0  # loop steps of one case (the trace's "of N")
    # whether a small batch may run the lead-in and the main phase as one loop: the
    # lead-in's observe and advance at every index (see start); opt-in, so a scenario
    # written for two phases (lead None in the second) keeps them
    one_loop_safe: bool = False
    # one-case's flags for each case column
    one_case_flags: Mapping[str, str] = {}
    # crash maps: (rows, columns) of each model's panel, and its colour-bar label
    map_axes: tuple[str, str] = ("", "")
    map_label: str = "crash %"
    map_panels_per_row: int = 0  # 0: every panel in one row
    map_annotate: bool = False  # write each cell's value (and scale the colours to the data)
    # the case leaves that fix the watched vehicle's lateral motion (:meth:`lateral_track`);
    # None: the scenario has no open-loop lateral track (models with a pre-pass cannot run)
    lateral_keys: tuple[str, ...] | None = None

    def __hash__(self) -> int:
        return id(self)

    def __eq__(self, other) -> bool:
        return self is other

    def __repr__(self) -> str:
        return f"<scenario {self.name}>"

    # ---- cases (host, numpy) --------------------------------------------------------
    def grid_frame(self, grid: str) -> pd.DataFrame:
        raise NotImplementedError

    def grid_names(self, grid: str) -> tuple[str, ...]:
        """Expand a grid name: one of :attr:`grids`, or 'all'."""
        if grid == "all":
            return self.grids
        if grid in self.grids:
            return (grid,)
        allowed = ", ".join((*self.grids, "all"))
        raise ValueError(f"speed_range must be one of {allowed}; got {grid!r}")

    def case_frame(self, grid: str = "all", cases: pd.DataFrame | None = None) -> pd.DataFrame:
        """The cases of a sweep: the reference grid(s), or validated user cases."""
        if cases is not None:
            return self.validate(cases).reset_index(drop=True)
        return pd.concat([self.grid_frame(g) for g in self.grid_names(grid)], ignore_index=True)

    def validate(self, df: pd.DataFrame) -> pd.DataFrame:
        """Check user cases (columns, numbers, ranges); a float frame or ``ValueError``."""
        return check_columns(df, self.ranges, self.units)

    def supports(self, model) -> str | None:
        """None if ``model`` can run here, else the reason it cannot (one line)."""
        if self.name not in model.checks:
            return f"{model.name} has no {self.name} check"
        if model.prepass is not None and self.lateral_keys is None:
            return f"{model.name} reads a lateral track, which {self.name} does not give"
        return None

    def model_for(self, model):
        """The model object the engine runs here (default: ``model``; a scenario that runs
        models with another scenario's checks returns a copy carrying them, see
        :mod:`jaxcutin.scenarios.alks_cut_in`)."""
        return model

    def make_cases(self, frame: pd.DataFrame, model, params, dtype):
        """``(cases, extra)``: the per-case leaves for ``model`` and extra result columns."""
        raise NotImplementedError

    def static(self, cases) -> object:
        """What fixes the scan's shape for ``cases`` (hashable; part of the compile key)."""
        return None

    # ---- kernel (pure, one case's scalars; see the module docstring) -------------------
    def start(self, c, static):
        """``(ego_x0_m, world, n_lead, lead_xs)``: the ego's first sample, the scenario's
        own state, and a lead-in phase (its length and per-index inputs; ``0, None``).
        With :attr:`one_loop_safe` the engine runs a small batch's lead-in and main phase
        as one loop (:func:`jaxcutin.engine.one_loop_for`): :meth:`observe` and
        :meth:`advance` then get a lead sample at every index, zeros past ``n_lead``, and
        must give there what they give without one (select the lead-in's values by the
        index, as ``cut_in`` does). That the bits are then the same is what XLA's
        compiles gave, not a guarantee: ``tests/test_models.py`` checks it."""
        raise NotImplementedError

    def n_steps(self, static) -> int:
        """Loop indices of the whole scan, the lead-in included."""
        raise NotImplementedError

    def observe(self, c, carry, k, lead):
        """The :class:`~jaxcutin.engine.Scene` at index ``k``. Its ``ttc_s`` must be given
        exactly when :attr:`measures_ttc` is set; ``active`` must imply the case has not
        ended (``~carry.done``), and ``ends`` must not fire with the model's stop."""
        raise NotImplementedError

    def advance(self, c, carry, scene, hit, k, lead, model, v_next):
        """``(world, plan)``: the scenario's state at ``k + 1`` and the ego's ``(x, v)``
        plan where the model does not drive it (None: the model always drives).
        ``v_next`` is the ego's speed at ``k + 1`` that the step's control set (read it
        where the model drives: elsewhere the plan's speed replaces it)."""
        raise NotImplementedError

    def crash_only(self) -> Scenario:
        """This scenario computing only what the crash, its type, the danger score and the
        minTTC need (for callers that read nothing else: rare events, crash boundaries);
        the same numbers for those. Default: itself (no extra measures to drop)."""
        return self

    def watched(self, scene):
        """``(candidates, which)``: the vehicles the ego may watch at this index (each an
        :class:`~jaxcutin.models.base.Obs`) and which of them ``scene.obs`` is (int). The
        perception layer delays each candidate along its own track and picks the one
        watched now (JRC-FSM's perception fork: the vehicle chosen at ``k``, as it was at
        ``k - d``). Their motion must not depend on the ego (it is recorded once, the
        scenario alone). Default: one vehicle, ``scene.obs``."""
        return (scene.obs,), jnp.zeros((), jnp.int32)

    def lateral_track(self, c, static):
        """:class:`~jaxcutin.models.base.LateralTrack`: the watched vehicle's lateral
        position, speed and width at every loop index, bit for bit what :meth:`observe`
        gives, computed open loop from the leaves :attr:`lateral_keys` alone."""
        raise NotImplementedError

    def fold_surrogates(self, carry, scene, chk, keep):
        """``(cfs, pfs)``: how FSM's surrogates of this step enter the outputs (``keep``:
        the step counts for the maxima)."""
        raise NotImplementedError

    def row(self, c, carry, new, scene, chk, base: dict) -> dict:
        """The trace row: ``base`` holds the engine's columns."""
        raise NotImplementedError

    def outcome(self, world) -> dict:
        """The scenario's own outputs from its final state."""
        return {}

    def trace_frame(self, df: pd.DataFrame) -> pd.DataFrame:
        """A trace's rows as users read them (default: the steps the loop ran)."""
        return df[df["active"]].reset_index(drop=True)

    # ---- outputs ----------------------------------------------------------------------
    def result_frame(self, model, frame: pd.DataFrame, extra: Mapping, out: Mapping,
                     protocol: str) -> pd.DataFrame:
        raise NotImplementedError

    def summary(self, results: pd.DataFrame) -> pd.DataFrame:
        raise NotImplementedError

    def jrc_parts(self, results: pd.DataFrame) -> Iterator[tuple[Path, np.ndarray, dict]]:
        """The reference-layout files as ``(relative path, rows, {header: column})``:
        ``rows`` positions in ``results``, the header JRC-FSM's, each naming the results
        column it holds (:func:`jaxcutin.io.write_jrc_layout` formats a column once for
        all its files). A scenario defines this or :meth:`jrc_frames`."""
        raise NotImplementedError

    def jrc_frames(self, results: pd.DataFrame) -> Iterator[tuple[Path, pd.DataFrame]]:
        """The reference-layout files as ``(relative path, frame)``; by default built from
        :meth:`jrc_parts`."""
        for rel, rows, cols in self.jrc_parts(results):
            frame = results.iloc[rows][list(cols.values())]
            frame.columns = list(cols)
            yield rel, frame

    def map_data(self, results: pd.DataFrame) -> dict[tuple, pd.DataFrame]:
        """The crash maps' matrices: ``{panel key: rows x columns of crash %}``."""
        rows, cols = self.map_axes
        return {(model,): g.pivot_table(index=rows, columns=cols, values="crash",
                                        aggfunc="mean") * 100
                for model, g in results.groupby("model", sort=False)}

    # ---- one-case ---------------------------------------------------------------------
    def from_flags(self, values: dict) -> dict:
        """Case columns from one-case's flag values (:attr:`one_case_flags`)."""
        return values

    def case_line(self, model: str, values: Mapping) -> str:
        """One-case's first line: the model and the case."""
        return f"model {model}, {self.name}: " + ", ".join(f"{k} {v:g}" for k, v in values.items())

    def describe(self, model, outcome: Mapping) -> list[str]:
        """Lines one-case prints about an outcome."""
        return [f"crash: {'yes' if outcome['crash'] else 'no'}"]

    def steps_of(self, trace: pd.DataFrame) -> int:
        """The loop steps a case can run (one-case's "steps run: N of M")."""
        return self.horizon_steps
