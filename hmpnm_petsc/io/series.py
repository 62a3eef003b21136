"""The time series of a run: one row per completed step, the same names in run.h5
(``/series/<name>``), in checkpoints and in ``hmpnm info`` (docs/file-format.md, "Series")."""

INT_SERIES = ("step", "n_full", "n_trapped", "flow_iterations", "active_set_iterations", "flow_pc_setups",
              "n_open_contacts", "mech_iterations", "mech_ksp_iterations", "n_wide_open", "n_unbonded")
FLOAT_SERIES = ("time", "p_in", "invaded_volume", "produced_volume", "saturation", "front_radius",
                "flux_rescale",
                "max_displacement", "max_contraction", "mean_aperture_change", "max_aperture_change", "wall_time",
                "max_gap")
SERIES = INT_SERIES + FLOAT_SERIES


def empty_series(history: dict | None = None) -> dict[str, list]:
    """Every series as a list, holding ``history`` (a restarted run's rows) where given."""
    return {k: list((history or {}).get(k, [])) for k in SERIES}
