"""Candidate causes of a discrepancy: each names the extended model that adds its effect to the
current model (ddsim.diagnose.model), neutral at the current fit, so that a score test on the
current residuals screens it and a cross-validated fit measures its gain (docs/diagnose.md)."""
from __future__ import annotations

import numpy as np

from ddsim.cloth import wang
from ddsim.cloth.models import BENDING, MEMBRANE  # noqa: F401  (re-exported for the scan)

CAUSES = ("hysteresis", "strain_stiffening", "anisotropy", "poisson_coupling", "bending_nonlinearity",
          "bending_anisotropy", "rate_dependence", "heterogeneity", "force_sensor_offset", "time_offset")

DESCRIPTIONS = {
    "hysteresis": "internal friction in the membrane: a Jenkins element per element and strain component, "
                  "yield stress s (N/m) reached over a stick strain e_s (both fitted)",
    "strain_stiffening": "one more control point on the stretch curves at the largest strain reached",
    "anisotropy": "separate warp and weft stretch curves",
    "poisson_coupling": ("warp-weft coupling term k G_uu G_vv (N/m) in the membrane energy, fitted as "
                         "rho = k / sqrt(k_uu(0) k_vv(0)), |rho| <= 0.9"),
    "bending_nonlinearity": "one more control point on the bending curves at the largest curvature reached",
    "bending_anisotropy": "separate warp and weft bending curves",
    "rate_dependence": "Kelvin-Voigt viscous membrane stress eta d eps/dt (eta in N s/m)",
    "heterogeneity": "membrane and bending stiffness times 1 + a inside a disc (centre and radius from a scan)",
    "force_sensor_offset": "a bias (N) per load cell, subtracted from its readings",
    "time_offset": "the force stream shifted in time against the geometry (s)",
}


def has_type(data, *types):
    return any(e.type in types for e in data.exps)


# what the Wang et al. 2011 tables represent by construction (ddsim.cloth.wang): C_uu and C_vv
# apart, C_uv, stiffness over the strain nodes, bending per fold-line angle over curvature knots
TABLE_CAUSES = ("anisotropy", "strain_stiffening", "poisson_coupling", "bending_nonlinearity", "bending_anisotropy")


def membrane_of(spec):
    """The spec's membrane curves."""
    return wang.COMPONENTS if spec.base == "wang" else MEMBRANE


def _table_covers(spec):
    grid = spec.curves[wang.COMPONENTS[0]]
    bends = [c for c in spec.curves if c.startswith("bend_")]
    out = ["anisotropy", "poisson_coupling"]
    if len(grid.strain) >= 2:
        out.append("strain_stiffening")
    if all(spec.curves[c].n >= 3 for c in bends):
        out.append("bending_nonlinearity")
    if len(bends) >= 2:
        out.append("bending_anisotropy")
    return out


def covers(spec):
    """Causes the model already represents."""
    if spec.base == "wang":
        out = _table_covers(spec)
    else:
        out = []
        if "stretch_weft" not in spec.ties:
            out.append("anisotropy")
        if "bend_weft" not in spec.ties:
            out.append("bending_anisotropy")
        if all(spec.curves[c].n >= 3 for c in ("stretch_warp", "stretch_weft")):
            out.append("strain_stiffening")
        if all(spec.curves[c].n >= 3 for c in ("bend_warp", "bend_weft")):
            out.append("bending_nonlinearity")
    for name, cause in (("friction", "hysteresis"), ("viscosity", "rate_dependence"), ("poisson", "poisson_coupling"),
                        ("patch", "heterogeneity"), ("bias", "force_sensor_offset"), ("time_offset", "time_offset")):
        if getattr(spec, name) is not None and cause not in out:
            out.append(cause)
    return out


def strain_level(data, spec, ev, curve="stretch_warp"):
    """90th percentile over frames of the 90th-percentile element strain of `curve` (a membrane
    term's label: for the Wang tables, G_uu)."""
    from ddsim.diagnose.model import scaled_model
    levels = []
    for e in data.exps:
        sim = ev.sims.get(e.name)
        if sim is None:
            continue
        m = scaled_model(e.scene.model, spec)
        terms = [t for t in (m.membrane_terms() if curve in MEMBRANE else m.terms) if t.curve == curve]
        for x in sim.xs:
            s = [np.abs(t.measure(x, hessian=False)[0] - t.rest)[t.weight > 0] for t in terms]
            if s and len(np.concatenate(s)):
                levels.append(np.percentile(np.concatenate(s), 90))
    return float(np.max(levels)) if levels else 0.0


def _add_knot(spec, curves, level):
    """Control points at half and at the full strain level reached (a linear curve gets two, so the
    stiffness can bend upwards; a refined one gets the level only)."""
    out = spec.copy()
    for c in curves:
        cur = out.curves[c]
        if level <= 1e-9 or np.min(np.abs(cur.knots - level)) < 0.15 * level:
            return None
        new = cur.with_knot(level)
        if cur.n == 1:
            new = new.with_knot(0.5 * level)
        out.values[c] = cur.stiffness(out.values[c], new.knots)
        out.curves[c] = new
    return out


def union(spec, exts):
    """One model holding every extension in `exts` ({cause: extended spec}) that only adds
    parameters to `spec` (an effect term, a load-cell bias, an untied curve) and the parameters
    each adds: (joint spec, {cause: [(kind, key)]}). All are neutral at the current fit, so the
    joint model simulates as `spec` does and its Jacobian holds every such candidate's columns
    (a history term's columns do not depend on another term at zero). Extensions that change a
    current parameter (a knot on a curve) or need a scan (the patch) are left out."""
    base = spec.layout()
    joint, added = spec.copy(), {}
    for cause, ext in exts.items():
        lay = ext.layout()
        if ext.patch is not None or not set(base) <= set(lay) or any(
                ext.curves[c] is not spec.curves[c] or not np.array_equal(ext.values[c], spec.values[c])
                for c in spec.free_curves):
            continue
        for c in set(spec.ties) - set(ext.ties):                 # untied: its own copy of the master
            joint.ties.pop(c, None)
            joint.values[c] = np.array(ext.values[c], float)
            joint.curves[c] = ext.curves[c]
        for name in ("friction", "viscosity", "poisson", "time_offset"):
            if getattr(spec, name) is None and getattr(ext, name) is not None:
                setattr(joint, name, getattr(ext, name))
        if spec.friction is None and ext.friction is not None:
            joint.friction_strain = ext.friction_strain
        if spec.bias is None and ext.bias is not None:
            joint.bias = {**(joint.bias or {}), **ext.bias}
        added[cause] = [(k, key) for k, key, n in lay if (k, key, n) not in base]
    return joint, added


def extend(cause, spec, data, ev):
    """The extended model for `cause` from the current `spec`, or None if it does not apply."""
    exps_of = lambda *t: [e for e in data.exps if e.type in t]  # noqa: E731
    if spec.base == "wang" and cause in TABLE_CAUSES:
        return None                     # the tables' grid is the user's choice (diagnose.baseline.table)
    any_cords = any(st.cords for st in data.streams.values())
    if cause == "anisotropy":
        if "stretch_weft" not in spec.ties or not exps_of("stretch", "corner_pull"):
            return None
        out = spec.copy()
        master = out.ties.pop("stretch_weft")
        out.values["stretch_weft"] = np.array(out.values[master], float)
        out.curves["stretch_weft"] = out.curves[master]        # the master's knots (after any refinement)
        return out
    if cause == "bending_anisotropy":
        if "bend_weft" not in spec.ties or not exps_of("bend"):
            return None
        out = spec.copy()
        master = out.ties.pop("bend_weft")
        out.values["bend_weft"] = np.array(out.values[master], float)
        out.curves["bend_weft"] = out.curves[master]
        return out
    if cause == "strain_stiffening":
        curves = [c for c in ("stretch_warp", "stretch_weft") if c not in spec.ties and spec.curves[c].n < 3]
        if not curves or not exps_of("stretch"):
            return None
        return _add_knot(spec, curves, strain_level(data, spec, ev, "stretch_warp"))
    if cause == "bending_nonlinearity":
        curves = [c for c in ("bend_warp", "bend_weft") if c not in spec.ties and spec.curves[c].n < 3]
        if not curves or not exps_of("bend"):
            return None
        return _add_knot(spec, curves, strain_level(data, spec, ev, "bend_warp"))
    if cause == "poisson_coupling":
        if spec.poisson is not None or spec.base != "stvk" or not exps_of("stretch"):
            return None
        return spec.copy(poisson=0.0)
    if cause == "hysteresis":
        if spec.friction is not None or not any_cords:
            return None
        return spec.copy(friction=0.0)
    if cause == "rate_dependence":
        if spec.viscosity is not None or not any_cords:
            return None
        return spec.copy(viscosity=0.0)
    if cause == "force_sensor_offset":
        if spec.bias is not None or not any_cords:
            return None
        names = sorted({c[1] for st in data.streams.values() for c in st.cords})
        return spec.copy(bias={n: 0.0 for n in names})
    if cause == "time_offset":
        if spec.time_offset is not None or not any_cords:
            return None
        return spec.copy(time_offset=0.0)
    if cause == "heterogeneity":
        return None                     # scanned separately (ddsim.diagnose.scan_patch)
    raise ValueError(f"unknown cause {cause!r}")
