"""Stress profiles, the momentum balance and the mu(I) rheology of steady chute flows.

Runs written with ``output.stress = true`` store the layer stress tensor (Cauchy, tension
positive, `datasets.schema`). Here, per run and layer, averaged over a time window:

- the shear stress ``tau = sigma_yx`` (downstream force across a horizontal plane) and the
  pressure ``p = -sigma_yy`` that plane carries; ``mu_eff = tau / p``;
- the overburden ``w``: the weight per unit length of the grains above the layer, from
  the area-fraction profile (a grain's mass is 4/pi times its area, m = d**2), averaged
  over the layer's heights (the layer's own grains count half). In steady flow that is
  uniform along the chute, momentum balance demands ``tau = w sin(beta)`` and
  ``p = w cos(beta)``, hence ``mu_eff = tan(beta)`` at every depth: ``balance_shear`` and
  ``balance_pressure`` are the relative residuals;
- the shear rate ``dvx/dy`` (centred differences of the vx profile) and the inertial number
  ``I = (dvx/dy) d / sqrt(p / rho)``, with d = 1 (the small-grain diameter, the unit of
  length) and rho = 4/pi (the grains' mass per area).

Bulk layers (``bulk``) are those that take part in the rheology and in the balance check:
above the bottom layer (the base's roughness) and below the top `SURFACE_LAYERS` occupied
layers (the free surface, where both stresses vanish and their ratio is noise), with
``p > 0`` and a positive shear rate for ``I``.

`mu_of_i` fits the standard form mu(I) = mu_s + (mu_2 - mu_s) / (1 + I_0 / I) (GDR MiDi
2004; Jop, Forterre & Pouliquen 2006) to the bulk points of every run; where it does not
apply (too few points, a range of I too narrow to constrain three parameters, a fit that
does not converge, a parameter whose error exceeds its value or that sits at its bound)
its parameters are NaN and ``verdict`` says why, starting with the words of
`FIT_DOES_NOT_APPLY`.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import xarray as xr

from analysis import ensemble as ens
from analysis import windows
from analysis.errors import AnalysisError
from datasets import schema

TIME, LAYER, RUN = schema.TIME, schema.LAYER, schema.RUN

#: Mass of a grain over its area (m = d**2, area pi d**2 / 4).
GRAIN_DENSITY = 4.0 / math.pi
#: Occupied layers at the top left out of the bulk (the free surface).
SURFACE_LAYERS = 2
#: A layer is occupied when it holds at least this many grains on average.
MIN_COUNT = 0.5
#: Fewest bulk points, and the smallest ratio of the largest to the smallest I, for a fit.
MIN_POINTS = 6
MIN_I_RATIO = 3.0
#: Verdicts (exact words: scripts may rely on them).
FITTED = "fitted"
FIT_DOES_NOT_APPLY = "mu(I) fit does not apply"

STRESS_VARS = ("stress_xx_layer", "stress_yx_layer", "stress_yy_layer",
               "kinetic_stress_yy_layer")


def stress_profiles(ds: xr.Dataset, *, t_min: float | None = None, t_max: float | None = None,
                    skip_spinup: bool = True) -> xr.Dataset:
    """Per run and layer, time means of the stresses and what follows from them (module doc).

    Parameters
    ----------
    ds : xarray.Dataset
        Runs with stresses (``output.stress = true``), as from `datasets.open_runs`.
    t_min, t_max : float, optional
        Time window [reduced time since the tilt].
    skip_spinup : bool
        Start each run's window after its spin-up (`analysis.windows.spinup_end`).

    Returns
    -------
    xarray.Dataset, dims (run, layer), computed
        ``tau``, ``p``, ``mu_eff``, ``w`` (overburden), ``balance_shear``,
        ``balance_pressure``, ``shear_rate``, ``inertial_number``, ``vx``, ``area_fraction``,
        ``bulk`` (bool); per run ``tan_beta``, ``base_x``, ``base_y`` (the base traction),
        ``weight`` (of all grains, per unit length), ``t_first``, ``t_last``, ``beta_deg``.

    Raises
    ------
    AnalysisError
        When a run has no stresses (its scene had ``output.stress = false``), or no
        stress samples in the window.
    """
    runs = ens.as_runs(ds)
    ens.require(runs, *STRESS_VARS, "stress_steps", "base_traction_x", "vx_layer", "count_layer",
                "area_fraction_layer", "profile_steps",
                why="the stresses are written by runs with output.stress = true")
    win = ens.time_window(runs, t_min, t_max)
    keep = xr.ones_like(win[TIME], dtype=bool)
    if skip_spinup:
        start = windows.spinup_end(runs)
        keep = keep & (win[TIME] >= start)
    names = [*STRESS_VARS, "stress_steps", "vx_layer", "count_layer", "area_fraction_layer",
             "profile_steps", "base_traction_x", "base_traction_y"]
    data = win[names].where(keep).compute()
    no_samples = [str(r) for r in data[RUN].values
                  if not (data["stress_steps"].sel({RUN: r}).fillna(0) > 0).any()]
    missing = [str(r) for r in data[RUN].values
               if bool(data["stress_yy_layer"].sel({RUN: r}).isnull().all())]
    bad = sorted(set(no_samples) | set(missing))
    if bad:
        raise AnalysisError(f"no stress samples in the window for run(s) {', '.join(bad[:5])}"
                            f"{' and more' if len(bad) > 5 else ''} (written without "
                            f"output.stress = true, or the window holds none)")
    ws = data["stress_steps"].fillna(0)
    wp = data["profile_steps"].fillna(0)

    def tmean(var, w):
        v = data[var]
        ok = v.notnull() & (w > 0)
        return (v.fillna(0) * w).where(ok, 0).sum(TIME) / w.where(ok, 0).sum(TIME)

    tau = tmean("stress_yx_layer", ws)
    p = -tmean("stress_yy_layer", ws)
    kinetic_p = -tmean("kinetic_stress_yy_layer", ws)
    phi = tmean("area_fraction_layer", wp)
    count = tmean("count_layer", wp)
    wv = data["count_layer"].fillna(0) * wp
    vx = (data["vx_layer"].fillna(0) * wv).sum(TIME) / wv.sum(TIME).where(wv.sum(TIME) > 0)

    bounds = np.asarray(runs["layer_bounds"].isel({RUN: 0}, missing_dims="ignore"))
    h = float(bounds[0, 1] - bounds[0, 0])
    centres = 0.5 * (bounds[:, 0] + bounds[:, 1])
    g = _run_param(runs, "g")
    beta = _run_param(runs, "beta_deg")
    length = _run_param(runs, "chute.length")
    weight = runs["mass"].sum("grain", skipna=True).compute() * g / length
    base_x, base_y = tmean("base_traction_x", ws), tmean("base_traction_y", ws)
    mass = GRAIN_DENSITY * phi.fillna(0) * h  # per unit length, per layer
    above = mass.isel({LAYER: slice(None, None, -1)}).cumsum(LAYER).isel(
        {LAYER: slice(None, None, -1)}) - mass
    w = (above + 0.5 * mass) * xr.DataArray(g, dims=RUN)
    sin_b = xr.DataArray(np.sin(np.radians(beta)), dims=RUN)
    cos_b = xr.DataArray(np.cos(np.radians(beta)), dims=RUN)
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = tau / p.where(p > 0)
        shear = xr.apply_ufunc(lambda a: np.gradient(a, centres, axis=-1), vx.fillna(0),
                               input_core_dims=[[LAYER]], output_core_dims=[[LAYER]])
        inertial = shear / np.sqrt(p.where(p > 0) / GRAIN_DENSITY)
        balance_shear = tau / (w * sin_b) - 1.0
        balance_pressure = p / (w * cos_b) - 1.0
    bulk = _bulk(count, p)
    layer = runs[LAYER]
    out = xr.Dataset(
        {
            "tau": tau.assign_attrs(long_name="shear stress sigma_yx", units="1"),
            "p": p.assign_attrs(long_name="pressure on horizontal planes, -sigma_yy",
                                units="1"),
            "kinetic_p": kinetic_p.assign_attrs(long_name="kinetic part of p", units="1"),
            "mu_eff": mu.assign_attrs(long_name="effective friction tau / p", units="1"),
            "w": w.assign_attrs(long_name="weight above the layer per unit length (layer "
                                          "mean)", units="1"),
            "balance_shear": balance_shear.assign_attrs(
                long_name="tau / (w sin beta) - 1", units="1"),
            "balance_pressure": balance_pressure.assign_attrs(
                long_name="p / (w cos beta) - 1", units="1"),
            "shear_rate": shear.assign_attrs(long_name="shear rate dvx/dy", units="1"),
            "inertial_number": inertial.where(bulk & (shear > 0)).assign_attrs(
                long_name="inertial number I = (dvx/dy) d / sqrt(p / rho)", units="1"),
            "vx": vx.assign_attrs(long_name="layer-averaged flow speed", units="1"),
            "area_fraction": phi.assign_attrs(long_name="area fraction", units="1"),
            "count": count.assign_attrs(long_name="mean number of grains in the layer",
                                        units="1"),
            "bulk": bulk,
            "tan_beta": xr.DataArray(np.tan(np.radians(beta)), dims=RUN),
            "base_x": base_x.assign_attrs(long_name="downstream force on the base per unit "
                                                    "length", units="1"),
            "base_y": base_y.assign_attrs(long_name="upward force on the base per unit length",
                                          units="1"),
            "weight": weight.assign_attrs(long_name="weight of all grains per unit length",
                                          units="1"),
            "t_first": data[TIME].where(ws > 0).min(TIME),
            "t_last": data[TIME].where(ws > 0).max(TIME),
        },
        coords={LAYER: layer, RUN: runs[RUN]},
    )
    for c in ens.run_coords(runs):
        out = out.assign_coords({c: runs[c]})
    out.attrs = {
        "convention": "Cauchy stress, tension positive: tau = sigma_yx, p = -sigma_yy",
        "bulk": f"above the bottom layer, below the top {SURFACE_LAYERS} occupied layers "
                f"(count >= {MIN_COUNT}), p > 0",
        "inertial_number": "I = (dvx/dy) d / sqrt(p / rho), d = 1, rho = 4/pi",
        "window": "the records in [t_min, t_max]"
                  + (" after each run's spin-up (" + windows.RULES["spinup"] + ")"
                     if skip_spinup else ""),
        "t_min": _f(t_min), "t_max": _f(t_max), "skip_spinup": int(skip_spinup),
    }
    return out


def _bulk(count: xr.DataArray, p: xr.DataArray) -> xr.DataArray:
    occupied = (count >= MIN_COUNT).to_numpy()
    bulk = np.zeros_like(occupied)
    for r in range(occupied.shape[0]):
        idx = np.flatnonzero(occupied[r])
        if idx.size > SURFACE_LAYERS + 1:
            top = idx[-SURFACE_LAYERS]  # first of the top SURFACE_LAYERS occupied layers
            bulk[r, 1:top] = occupied[r, 1:top]
    return (xr.DataArray(bulk, dims=count.dims, coords=count.coords) & (p > 0)).assign_attrs(
        long_name="bulk layer (in the balance check and the mu(I) points)")


def momentum_balance(prof: xr.Dataset) -> xr.Dataset:
    """Per run: the largest |residual| of the shear and pressure balance over its bulk
    layers, how many bulk layers there are, their mean mu_eff, and the base traction's
    relative residuals against the weight (``base_balance_x``, ``base_balance_y``)."""
    b = prof["bulk"]
    return xr.Dataset({
        "max_balance_shear": abs(prof["balance_shear"].where(b)).max(LAYER),
        "max_balance_pressure": abs(prof["balance_pressure"].where(b)).max(LAYER),
        "n_bulk": b.sum(LAYER),
        "mu_eff_bulk": prof["mu_eff"].where(b).mean(LAYER),
        "tan_beta": prof["tan_beta"],
        # the base carries the weight: base_x = W sin(beta), base_y = -W cos(beta)
        "base_balance_x": prof["base_x"] / (prof["weight"] * np.sin(np.arctan(prof["tan_beta"])))
        - 1.0,
        "base_balance_y": -prof["base_y"] / (prof["weight"] * np.cos(np.arctan(prof["tan_beta"])))
        - 1.0,
    })


def mu_i_model(i, mu_s, mu_2, i_0):
    """mu(I) = mu_s + (mu_2 - mu_s) / (1 + I_0 / I)."""
    return mu_s + (mu_2 - mu_s) / (1.0 + i_0 / i)


def mu_of_i(prof: xr.Dataset) -> xr.Dataset:
    """Fit `mu_i_model` to the bulk (I, mu_eff) points of every run of `prof`.

    Returns
    -------
    xarray.Dataset
        ``mu_s``, ``mu_2``, ``i_0`` and their standard errors (``*_se``, from the fit's
        covariance with the residual scatter; points from one run are correlated, so
        these are lower bounds), ``n_points``, ``i_min``, ``i_max``, ``rms``, ``verdict``
        (`FITTED` or `FIT_DOES_NOT_APPLY` and the reason); the points as ``point_i``,
        ``point_mu`` along ``point``.
    """
    from scipy.optimize import curve_fit

    others = _differ_besides_slope(prof)
    i = prof["inertial_number"].to_numpy().ravel()
    mu = prof["mu_eff"].to_numpy().ravel()
    ok = np.isfinite(i) & np.isfinite(mu) & (i > 0)
    i, mu = i[ok], mu[ok]
    nan = math.nan
    params = dict(mu_s=nan, mu_2=nan, i_0=nan, mu_s_se=nan, mu_2_se=nan, i_0_se=nan, rms=nan)
    verdict = FITTED
    if others:
        verdict = (f"{FIT_DOES_NOT_APPLY}: the runs differ in {', '.join(others)} besides "
                   f"the slope (one mu(I) curve is fitted to the runs of one scene at several "
                   f"slopes: select them, e.g. by that parameter)")
    elif i.size < MIN_POINTS:
        verdict = f"{FIT_DOES_NOT_APPLY}: {i.size} bulk points (needs {MIN_POINTS})"
    elif i.max() / i.min() < MIN_I_RATIO:
        verdict = (f"{FIT_DOES_NOT_APPLY}: I spans only {i.min():.3g} .. {i.max():.3g} "
                   f"(needs a ratio of {MIN_I_RATIO:g}: runs at more slopes)")
    else:
        lower, upper = np.array([0.0, 0.0, 1e-6]), np.array([5.0, 10.0, 10.0])
        guess = (float(np.clip(mu.min(), 0.0, 5.0)), float(np.clip(mu.max() + 0.05, 0.0, 10.0)),
                 float(np.clip(np.median(i), 1e-6, 10.0)))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                best, cov = curve_fit(mu_i_model, i, mu, p0=guess, bounds=(lower, upper),
                                      maxfev=20000)
            se = np.sqrt(np.diag(cov))
            at_bound = np.isclose(best, lower) | np.isclose(best, upper)
            if not np.all(np.isfinite(se)) or np.any(se > np.abs(best)) or at_bound.any():
                raise RuntimeError(
                    "the points do not constrain the three parameters (an error larger "
                    "than its value, or a parameter at its bound: runs at more slopes)")
            params.update(mu_s=best[0], mu_2=best[1], i_0=best[2], mu_s_se=se[0],
                          mu_2_se=se[1], i_0_se=se[2],
                          rms=float(np.sqrt(np.mean((mu_i_model(i, *best) - mu) ** 2))))
        except (RuntimeError, ValueError) as e:
            verdict = f"{FIT_DOES_NOT_APPLY}: {e}"
    out = xr.Dataset({k: xr.DataArray(v) for k, v in params.items()})
    out["n_points"] = xr.DataArray(int(i.size))
    out["i_min"] = xr.DataArray(float(i.min()) if i.size else nan)
    out["i_max"] = xr.DataArray(float(i.max()) if i.size else nan)
    out["verdict"] = xr.DataArray(verdict)
    out["point_i"] = xr.DataArray(i, dims="point")
    out["point_mu"] = xr.DataArray(mu, dims="point")
    out.attrs = {"model": "mu(I) = mu_s + (mu_2 - mu_s) / (1 + I_0 / I)",
                 "errors": "from the least-squares covariance scaled by the residual "
                           "scatter; points of one run are correlated: lower bounds"}
    return out


def _differ_besides_slope(prof: xr.Dataset) -> list[str]:
    """The scene parameters other than the slope whose value differs between the runs."""
    if RUN not in prof.dims or prof.sizes[RUN] < 2:
        return []
    names = ens.differing_parameters(prof, [[r] for r in range(prof.sizes[RUN])])
    slope = {"beta", "beta_deg", "protocol.beta_deg"}
    return [n for n in names if n not in slope and ens.SHORT_PATHS.get(n, n) not in slope]


def _run_param(runs: xr.Dataset, name: str) -> np.ndarray:
    if name not in runs.coords:
        raise AnalysisError(f"the runs do not record {name}")
    return np.asarray(runs[name].to_numpy(), dtype=float)


def _f(v):
    return float("nan") if v is None else float(v)
