"""The coupled solver step: owns the state, calls flow, invasion (and mechanics) in order.

One step (docs/model.md section 8): classify throats and solve the pressure with the rate constraint,
take the event time step and update saturations, detect trapping, check percolation, then let the
mechanics (when enabled) move the grains and update the apertures for the next step.  The loop
around it, with output, checkpoints, signals and progress, is the controller's (jobs/controller.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from ..core.config import Config
from .flow import PressureSolver
from ..physics.invasion import (advance_saturation, batch_totals, batched_threshold, event_time_step, fill_batch,
                                filling_pores, find_trapped, gather_fill_times, keeps_trapped_set, percolated,
                                trapping_change, trapping_share)
from ..grid.lattice import Lattice

_EV_INVASION = PETSc.Log.Event("hmpnm.invasion")

@dataclass
class State:
    """Everything that evolves.  Fields are PETSc Vecs on the lattice's DMs (owned blocks in global
    PETSc order); scalars are replicated on every rank."""
    s: PETSc.Vec            #: saturation S of the invading fluid, per pore
    trapped: PETSc.Vec      #: 1.0 for trapped pores
    p: PETSc.Vec            #: pressure [Pa] of the last solve; trapped pores keep their frozen value
    r: PETSc.Vec            #: throat radii [m] (dof: the throat on the upper face along x, y[, z])
    r0: PETSc.Vec           #: initial throat radii [m]
    u: PETSc.Vec            #: grain displacements [m] (node DMDA, dof u_x, u_y[, u_z])
    #: with shear (mechanics.shear_ratio > 0): 1.0 where the contact leaving the node along +d is
    #: bonded (dof d), and the tangential references [m] (dof: hertz_network.tangential_pairs)
    bond: PETSc.Vec | None = None
    shear_ref: PETSc.Vec | None = None
    step: int = 0
    time: float = 0.0
    p_in: float = 0.0
    percolated: bool = False
    produced_volume: float = 0.0   #: invading fluid that left through full outlet pores [m^3]

    def destroy(self) -> None:
        for vec in (self.s, self.trapped, self.p, self.r, self.r0, self.u, self.bond, self.shear_ref):
            if vec is not None:
                vec.destroy()

    @classmethod
    def initial(cls, lat: Lattice) -> "State":
        s = lat.pore_vec(lat.owned(lat.inlet).astype(float))
        radii = lat.initial_apertures()
        u = lat.global_vec(lat.da_node)
        u.set(0.0)
        bond = ref = None
        m = lat.cfg.mechanics
        if m.enabled and m.shear_ratio > 0:       # every contact starts bonded, without tangential force
            bond = lat.global_vec(lat.node_da(lat.dim))
            bond.set(1.0)
            ref = lat.global_vec(lat.node_da(lat.dim * (lat.dim - 1)))
            ref.set(0.0)
        return cls(s=s, trapped=lat.pore_vec(), p=lat.pore_vec(), r=lat.throat_vec(*radii),
                   r0=lat.throat_vec(*radii), u=u, bond=bond, shear_ref=ref)


class Simulation:
    """The coupled step of one configuration on one lattice (the solver; the controller runs it)."""

    def __init__(self, cfg: Config, lat: Lattice, state: State | None = None):
        self.cfg, self.lat = cfg, lat
        self.state = state or State.initial(lat)
        self.flow = self.mechanics = None
        try:
            self.flow = PressureSolver(lat, cfg)
            if cfg.mechanics.enabled:
                from .mechanics import MechanicsSolver
                self.mechanics = MechanicsSolver(lat, cfg)
        except BaseException:            # a bad -flow_ or -mech_ option: the caller gets no Simulation
            if self.flow is not None:
                self.flow.destroy()
            if state is None:
                self.state.destroy()     # the state made here goes with it
            raise
        self.n_open = 0
        self.steady = False
        self.last_flow = None                   #: the FlowResult of the last step
        self._warned: set[str] = set()
        #: the controller's values for the step's last reduction, the series row's: a callable that
        #: returns this rank's [wall time [s], further maxima...], asked once per step where the row
        #: is reduced (_deform, or measures() without mechanics); None: the row has no wall time
        self.at_row = None
        #: (step, the reduced values of at_row()) of the last row reduced with them
        self.row_extras = None
        self._reduced_row = None                # (step, sums, maxima) reduced by _deform
        self._relabel = None                    # the owned full mask whose trapped set _deform labels
        # The next pressure solve's flags (pore filled, breakthrough) where this process's last step
        # reduced them already: (True, percolated) after a step that filled a pore, else None.
        self._flow_flags = None

    def destroy(self, state_too: bool = True) -> None:
        """Free the PETSc objects of the solvers (and of the state, unless ``state_too`` is False)."""
        self.flow.destroy()
        if self.mechanics is not None:
            self.mechanics.destroy()
        for vec in getattr(self, "_kept", {}).values():
            vec.destroy()
        if state_too:
            self.state.destroy()

    # ------------------------------------------------------------ measures
    def _front_distance(self) -> float:
        """This rank's largest distance [m] from the lattice centre to the centre of a full pore (0 if none)."""
        lat = self.lat
        full = lat.pores(self.state.s) >= 1.0
        x = [(lat.owned(c) + 0.5) * lat.l - lat.center()[0] for c in lat.coords]
        d = (np.hypot(*x) if lat.dim == 2 else np.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2))[full]
        return float(d.max()) if d.size else 0.0

    def front_radius(self) -> float:
        """Largest distance [m] from the lattice centre to the centre of a full pore; collective."""
        return self.lat.max(self._front_distance())

    # ------------------------------------------------------------ one step
    def step(self) -> None:
        lat, st = self.lat, self.state
        k = st.step + 1
        self._keep_step_start()
        s_pad = lat.padded(lat.da_pore, st.s)
        trapped_pad = lat.padded(lat.da_pore, st.trapped) > 0.5
        p_pad = lat.padded(lat.da_pore, st.p)
        r_pad = lat.padded(lat.da_throat, st.r)
        known, self._flow_flags = self._flow_flags, None
        res = self.flow.solve(k, s_pad, trapped_pad, p_pad, tuple(r_pad[..., d] for d in range(lat.dim)), p_pad,
                              known=known, gather_filling=self.cfg.run.step_rule == "batched")
        self.last_flow = res

        with _EV_INVASION:
            s = lat.pores(st.s)
            any_filled, changes = self._advance(s, res, s_pad >= 1.0)
            st.s.assemble()
            lat.pores(st.p)[:] = lat.owned(res.p)
            st.p.assemble()
            full = s >= 1.0
        # What the step changed, in one reduction: how many pores filled, whether one of them cut
        # the defending network (then the trapped set is labelled again), whether one is at the
        # outlet.  A batched step has them already (_advance): from its gathered pores, or reduced
        # with its placed volume where it filled one pore.
        if changes is None:
            changes, _ = self._step_changes(s_pad >= 1.0, full, any_filled)
        change, perc = changes
        self._relabel = None
        if any_filled and not keeps_trapped_set(change):
            if self.mechanics is not None:
                # Labelled after the mechanics, whose solve does not read it, so that its collective
                # is the series row's (_deform).
                self._relabel = full
            else:
                lat.pores(st.trapped)[:] = find_trapped(lat, full)
                st.trapped.assemble()
        st.step = k
        st.p_in = res.p_in
        st.percolated = bool(perc)
        # The pore that filled is new to the next solve; percolated is its breakthrough flag.
        next_flags = (True, st.percolated) if any_filled else None
        if self.mechanics is not None:
            self._deform(k)
        self._flow_flags = next_flags

    def _deform(self, k: int) -> None:
        """Mechanics with this step's pressure, then the apertures the next step will see."""
        lat, st, mech = self.lat, self.state, self.mechanics
        if st.bond is not None:
            # The bonds of this step, from the contacts as the last step left them (docs/model.md 14):
            # updated here rather than after the solve, so that a saved state holds the bonds its
            # displacement is in equilibrium with.
            mech.update_bonds(st.u, st.bond, st.shear_ref)
        mech.solve(k, st.p, st.u, st.bond, st.shear_ref, state_later=True)
        targets = [np.stack(mech.throat_apertures(lat.throats(st.r0)), axis=-1)]
        limit = self.cfg.mechanics.max_aperture_step
        r = lat.throats(st.r)
        if limit > 0:
            # Open contacts make the one-pass coupling chatter (docs/model.md section 10, chatter): let each aperture move
            # by at most `limit` of itself per step, so it follows the mechanics over a few steps.
            targets.append(r + np.clip(targets[0] - r, -limit * r, limit * r))
        # The contact state and the series row of this step in one reduction.  Whether the apertures
        # are limited depends on the open contacts of the whole lattice, known only after it: the
        # row's aperture measures are reduced for both candidates, and the one taken is kept.
        # Where the step relabels the trapped set (step()), its allgather carries the reduction too:
        # every rank learns the global number of trapped pores from it (invasion.TrappingShare).
        c_sums, c_maxima = mech.contact_shares
        trapping = trapping_share(lat, self._relabel) if self._relabel is not None else None
        self._relabel = None
        row_sums, row_maxima = self._row_shares(targets, self._extras())
        if trapping is None:
            sums, maxima = lat.combined(sums=c_sums + row_sums, maxima=c_maxima + row_maxima)
        else:
            sums, maxima, every = lat.gathered(trapping.payload, sums=c_sums + row_sums,
                                               maxima=c_maxima + row_maxima)
            sums[len(c_sums) + 2] = self._take_trapped(trapping, every)    # the row's trapped pores
        mech.take_contact_state(sums[:2], maxima[:2])
        self.n_open = mech.n_open()
        pick = 1 if limit > 0 and self.n_open > 0 else 0
        self._reduced_row = (k, *self._row_of(sums[2:], maxima[2:], len(targets), pick))
        self._keep_extras(k, self._reduced_row[2])
        r[:] = targets[pick]
        st.r.assemble()

    def _take_trapped(self, trapping, every) -> int:
        """The trapped set from every rank's share of its labelling; returns the global count."""
        mask, count = trapping.finish(every)
        self.lat.pores(self.state.trapped)[:] = mask
        self.state.trapped.assemble()
        return count

    # r is not kept: it changes only after the mechanics of the step has succeeded.
    _KEPT = ("s", "trapped", "p", "u")
    _KEPT_SCALARS = ("step", "time", "p_in", "percolated", "produced_volume")

    def _keep_step_start(self) -> None:
        """Copy the state at the start of the step, so that a solver failure in it can leave the
        last good state behind (a mechanics failure comes after S and p have moved)."""
        if not hasattr(self, "_kept"):
            self._kept = {name: getattr(self.state, name).duplicate() for name in self._KEPT}
        for name in self._KEPT:
            getattr(self.state, name).copy(self._kept[name])
        self._kept_scalars = {name: getattr(self.state, name) for name in self._KEPT_SCALARS}
        self._kept_flow = self.flow.memory()
        self._kept_mech = self.mechanics.memory() if self.mechanics is not None else None

    def restore_step_start(self) -> None:
        """Back to the state at the start of the step being taken (after a solver failure)."""
        self._flow_flags = None
        if not hasattr(self, "_kept"):
            return
        for name in self._KEPT:
            self._kept[name].copy(getattr(self.state, name))
        for name, value in self._kept_scalars.items():
            setattr(self.state, name, value)
        # The solver's memory too: a checkpoint of this state must restart as the run would have
        # gone on from it (the failed step may have rebuilt the preconditioner).
        self.flow.restore_memory(self._kept_flow)
        if self._kept_mech is not None:
            self.mechanics.restore_memory(self._kept_mech)

    def _step_changes(self, full_before_pad, full, any_filled, sums=()):
        """The step's changes summed over ranks in one reduction: ``(trapping_change summed,
        percolated)``, and the totals of this rank's ``sums`` put before them (a batched step's
        placed volume and filled pores).  Without ``any_filled`` (known to every rank) no pore
        filled and the trapping counts are zero."""
        lat = self.lat
        change = trapping_change(lat, full_before_pad, full) if any_filled else (0, 0)
        total, (perc,) = self.lat.combined(sums=[*sums, *change], maxima=[percolated(lat, full)])
        return (total[len(sums):], bool(perc)), total[:len(sums)]

    def _advance(self, s, res, full_before_pad):
        """Time step and saturation update (docs/model.md section 4); advances the clock.  Returns
        whether a pore filled, and the step's changes where a batched step has them already (see
        step()), else None."""
        lat, st, run = self.lat, self.state, self.cfg.run
        earliest = filling = None
        if run.step_rule == "batched":
            if res.filling is not None:
                # Gathered by the pressure solve's last comparison (flow.py), before the inflows'
                # rescaling, which every rank now knows.
                earliest, filling = filling_pores(res.filling, res.flux_rescale)
            else:
                earliest, filling = gather_fill_times(lat, s, res.inflow)     # one collective for both
        dt, filled = event_time_step(lat, s, res.inflow, run.ds_max, run.dt_max, earliest)
        dt, filled = self._cap_to_end(dt, filled)
        if not np.isfinite(dt):
            # After breakthrough with every interface throat closed, all injected fluid leaves through
            # the outlet and nothing changes any more: a steady state, which ends the run.
            self.steady = True
            dt = 0.0
        any_filled = filled >= 0
        batch = run.step_rule == "batched" and any_filled
        if batch:
            threshold = batched_threshold(lat, s, res.inflow, run.batch_fraction, run.batch_max_pores, filling.times)
            batch = self._cap_to_end(threshold, 0)[0] == threshold    # no end time/volume inside it
        changes = None
        if batch:
            placed, n_filled = fill_batch(lat, s, res.inflow, threshold)
            placed_all, n_all, at_outlet = batch_totals(filling, threshold)
            if n_all > 1:
                # The gathered pores say it all: the volume placed, and breakthrough.  With more
                # than one pore filled the trapped set is labelled again whatever the trapping
                # test would say (keeps_trapped_set), so the step needs no reduction of its own.
                changes, placed, n_filled = ((n_all, 0), self.state.percolated or at_outlet), placed_all, n_all
            else:
                # One pore: whether it cut the defending network is known to its owner only.  The
                # step's changes in the same reduction as the placed volume.
                changes, (placed, n_filled) = self._step_changes(full_before_pad, s >= 1.0, True,
                                                                 (placed, n_filled))
            # The inflows sum to q - Q_prod: the time that places exactly this volume.
            dt = placed / (self.cfg.injection.rate - res.production)
            any_filled = n_filled > 0
        else:
            advance_saturation(lat, s, res.inflow, dt, filled)
        st.time += dt
        st.produced_volume += res.production * dt
        return any_filled, changes

    def _cap_to_end(self, dt, filled):
        run, q, t = self.cfg.run, self.cfg.injection.rate, self.state.time
        limits = []
        if run.end_time > 0:
            limits.append(run.end_time - t)
        if run.end_volume > 0:
            limits.append(run.end_volume / q - t)
        for lim in limits:
            if lim < dt:
                dt, filled = max(lim, 0.0), -1
        return dt, filled

    def measures(self, wall_time: float | None = None) -> dict:
        """The series row of the last step (io/series.py); collective, in one reduction (made by the
        step already where the mechanics ran).  With ``wall_time`` (this rank's seconds since the
        run started; ignored where :attr:`at_row` gives it) the row holds the largest over ranks;
        without it, no ``wall_time``.

        The deformation measures: max |u| [m], and the signed mean and largest absolute aperture
        change [m] against the initial apertures, over the throats that exist."""
        st, lat, res, mech = self.state, self.lat, self.last_flow, self.mechanics
        kept = self._reduced_row
        if kept is not None and kept[0] == st.step and (wall_time is None or len(kept[2]) > 3):
            # Reduced by this step's mechanics already (_deform), with the wall time read then where
            # one is asked for.
            _, sums, maxima = kept
        else:
            extras = self._extras() if self.at_row is not None else [wall_time] if wall_time is not None else []
            sums, maxima = self._row_of(*lat.combined(*self._row_shares([lat.throats(st.r)], extras)), 1, 0)
            self._keep_extras(st.step, maxima)
        invaded = sums[0] * lat.pore_volume
        row = dict(step=st.step, time=st.time, p_in=st.p_in, invaded_volume=invaded,
                   produced_volume=st.produced_volume,
                   saturation=invaded / (lat.n_pores * lat.pore_volume),
                   n_full=int(sums[1]), n_trapped=int(sums[2]),
                   flow_iterations=res.ksp_iterations, active_set_iterations=res.active_set_iterations,
                   flow_pc_setups=res.pc_setups,
                   front_radius=maxima[0], flux_rescale=res.flux_rescale,
                   n_open_contacts=self.n_open,
                   mech_iterations=mech.iterations if mech else 0,
                   mech_ksp_iterations=mech.ksp_iterations if mech else 0,
                   max_displacement=maxima[1], mean_aperture_change=sums[3] / lat.n_throats,
                   max_aperture_change=maxima[2],
                   max_contraction=mech.max_contraction if mech else 0.0,
                   max_gap=mech.max_gap if mech else 0.0,
                   n_wide_open=mech.n_wide_open if mech else 0,
                   n_unbonded=mech.n_unbonded if mech else 0)
        if wall_time is not None:
            row["wall_time"] = maxima[3]
        return row

    def _extras(self) -> list:
        return [float(v) for v in self.at_row()] if self.at_row is not None else []

    def _keep_extras(self, step: int, maxima) -> None:
        if self.at_row is not None:
            self.row_extras = (step, [float(v) for v in maxima[3:]])

    def _row_shares(self, radii: list, extras: list) -> tuple[list, list]:
        """This rank's shares of the series row's reduced values (see :meth:`measures`), for each
        candidate of the owned throat radii in ``radii`` [m]: sums (saturation, full and trapped
        pores, then the aperture change of each candidate) and maxima (front distance,
        displacement, then the largest aperture change of each candidate, then ``extras``: the
        wall time and the controller's values, see :attr:`at_row`)."""
        st, lat = self.state, self.lat
        s, trapped = lat.pores(st.s), lat.pores(st.trapped)
        u = st.u.getArray().reshape(-1, lat.dim)
        r0 = lat.throats(st.r0)
        dr = [(r - r0) * (r0 > 0) for r in radii]
        return ([s.sum(), (s >= 1.0).sum(), trapped.sum()] + [d.sum() for d in dr],
                [self._front_distance(), np.sqrt((u ** 2).sum(axis=1)).max() if u.size else 0.0]
                + [np.abs(d).max() if d.size else 0.0 for d in dr] + list(extras))

    @staticmethod
    def _row_of(sums, maxima, candidates: int, pick: int) -> tuple[list, list]:
        """The reduced values of :meth:`_row_shares` for candidate ``pick`` of ``candidates``, in
        the order :meth:`measures` reads: sums (saturation, full, trapped, aperture change), maxima
        (front, displacement, aperture change, then the extras: wall time, ...)."""
        return ([*sums[:3], sums[3 + pick]],
                [*maxima[:2], maxima[2 + pick], *maxima[2 + candidates:]])

    def flags(self) -> dict:
        """What, besides the state and the series, decides how the run goes on (a checkpoint keeps it):
        whether it reached a steady state, and which warnings it has given."""
        return {"steady": bool(self.steady), "warned": sorted(self._warned)}

    def restore_flags(self, flags: dict | None) -> None:
        if flags:
            self.steady = bool(flags.get("steady", False))
            self._warned = set(flags.get("warned", ()))

    def deformation_warnings(self, row: dict) -> list[str]:
        """The warnings to print, each once in a run, where the small-displacement lattice strains: the lattice
        stays topologically fixed and contacts follow Hertz whatever the displacement, so grain
        displacements of a sizeable part of a spacing (long chains at large N) or overlaps of a
        sizeable part of a grain radius are outside what the model describes (docs/model.md 10)."""
        m = self.cfg.mechanics
        if self.mechanics is None:
            return []
        warned, out = self._warned, []
        checks = (("displacement", row["max_displacement"], m.warn_displacement * self.lat.l,
                   f"{m.warn_displacement:g} grain spacings", self.lat.l, "l"),
                  ("contraction", row["max_contraction"], m.warn_contraction * self.lat.a,
                   f"{m.warn_contraction:g} a", self.lat.a, "a"),
                  ("gap", row["max_gap"], m.warn_gap * self.lat.l, f"{m.warn_gap:g} grain spacings", self.lat.l, "l"))
        for name, value, limit, text, unit, label in checks:
            if name not in warned and value > limit:
                warned.add(name)
                what = {"displacement": "a grain has moved by", "contraction": "a contact overlaps by",
                        "gap": "an open contact gapes by"}[name]
                out.append(f"hmpnm: warning: at step {row['step']} {what} {value:.3g} m = "
                                f"{value / unit:.2f} {label}, more than {text} (mechanics.warn_{name}): the "
                                f"lattice stays topologically fixed and contacts stay Hertzian, so the model's "
                                f"small-displacement assumptions strain here")
        return out

    # ------------------------------------------------------------ the end
    def finished(self) -> bool:
        run, st = self.cfg.run, self.state
        if self.steady or (run.stop_at_percolation and st.percolated):
            return True
        if run.max_steps and st.step >= run.max_steps:
            return True
        eps = 1e-12
        if run.end_time and st.time >= run.end_time * (1 - eps):
            return True
        if run.end_volume and st.time * self.cfg.injection.rate >= run.end_volume * (1 - eps):
            return True
        return False
