"""How each result reads for a person, one function per output kind (the JSON of each is its record's
to_json, or the results file's line): `fit` for `usdfog fit`, `render` for `usdfog render`'s last
line, `shot` for a line of `usdfog batch`, `scene` for `usdfog inspect`. No other module formats
these results."""

from __future__ import annotations


def fit(summary) -> str:
    """`usdfog fit`: its result (job.FitSummary or job.SequenceSummary) for a person (without --json)."""
    where = summary.output if summary.output is not None else "nothing written"
    if hasattr(summary, "frames"):      # a sequence: the whole, then a line per frame
        lines = [f"{where}: {summary.message}, {summary.evaluations} evaluations, {summary.seconds:.2f} s ({summary.status})"]
        lines += [f"  frame {frame}: objective {s.objective_final:.3g} in {s.evaluations} evaluations, "
                  f"{s.seconds:.2f} s ({s.status})" for frame, s in summary.frames]
        return "\n".join(lines)
    lines = [f"{where}: objective {summary.objective_initial:.6g} -> {summary.objective_final:.6g} in "
             f"{summary.evaluations} evaluations, {summary.seconds:.2f} s ({summary.status})"]
    for name, value in summary.parameters.items():
        given = summary.conditional.get(name)
        lines.append(f"  {name} = {value}" + ("" if given is None else " (given " + ", ".join(
            f"the held {n} = {v:g}" for n, v in given.given.items()) + ")"))
    for name, held in summary.undetermined.items():
        lines.append(f"  {name}: undetermined by the patterns{held.trade_note}; kept at {held.value:g} ({held.kept} value)")
    if summary.polish is not None:
        p = summary.polish
        held_out = ("" if p.held_out_initial is None else
                    f", held-out error {255 * p.held_out_initial:.1f}/255 -> {255 * p.held_out_final:.1f}/255")
        kept = "" if p.kept == "polish" else "; worse: the fast fit's values are kept"
        lines.append(f"  path-traced polish: objective {p.objective_initial:.4g} -> {p.objective_final:.4g}{held_out}, "
                     f"{p.renders} renders ({p.resolution[0]}x{p.resolution[1]}, {p.spp} spp), {p.seconds:.1f} s{kept}")
    return "\n".join(lines)


def scene(d: dict) -> str:
    """`usdfog inspect`: the scene as report.describe gives it (`d`), a line per part."""
    from .report import MEASURES
    c = d["camera"]
    lines = [f"stage     {d['stage']}  at time " + ("Default" if d["time"] is None else f"{d['time']:g}")
             + f", metersPerUnit {d['metersPerUnit']:g}, upAxis {d['upAxis']}",
             f"camera    {c['path']}  {c['projection']}, focal {c['focalLength']:g}, aperture "
             f"{c['aperture'][0]:g} x {c['aperture'][1]:g}, clipping {c['clippingRange'][0]:g}..{c['clippingRange'][1]:g}"]
    for l in d["lights"]:
        key, what = MEASURES[l["kind"]]
        spot = f", spot cone {l['spot']['coneAngle']:g} deg softness {l['spot']['coneSoftness']:g}" if l["spot"] else ""
        size = " x ".join(f"{k} {v:g}" for k, v in l["size"].items()) + f", area {l['area']:g}; " if l["size"] else ""
        sampled = (f", rendered as {l['emitters']} {'directions' if l['kind'] == 'dome' else 'cells'}"
                   if l["size"] or l["kind"] == "dome" else "")
        lines.append(f"light     {l['path']}  {l['kind']}, {size}L = {l['emission']} nits, {what} = {l[key]}{spot}{sampled}")
        if l["position"] is not None:
            w, h = c["resolution"]
            where = ("behind the camera" if l["pixel"] is None else
                     f"{l['pixel'][0]:.2f},{l['pixel'][1]:.2f}" + ("" if l["inFrame"] else " (outside the frame)"))
            lines.append(f"pixel     {l['path']}  {where} in the {w}x{h} scene image")
        if l["culled"]:
            lines.append(f"culled    {l['path']}: left out of renders at tolerance {l['culled']['tolerance']:g}/255: "
                         f"{l['culled']['reason']}")
    m = d["medium"]
    if m:
        lines.append(f"medium    {m['path']}  sigma_t {m['extinction']:g} per scene unit ({m['extinctionPerMetre']:g} "
                     f"per metre), albedo {m['albedo']:g}, L_m {m['ambient']:g} nits, box "
                     f"{m['extent'][0]}..{m['extent'][1]}")
        if m["height"]:
            lines.append(f"          height fog: sigma_t falls off as exp(-(h - {m['height']['origin']:g}) / "
                         f"{m['height']['falloff']:g}), h the height along upAxis {d['upAxis']} in scene units "
                         "(sigma_t above is at the origin)")
        if m["grid"]:
            g = m["grid"]
            lines.append(f"          density grid {g['field']}: \"{g['fieldName']}\" of {g['file']}, "
                         f"{'x'.join(map(str, g['voxels']))} voxels, density {g['density']['min']:g}.."
                         f"{g['density']['max']:g} (mean {g['density']['mean']:g}) per scene unit; sigma_t above "
                         "is usdfog:density:scale, a factor on it, and the box is in the grid's index space")
    else:
        lines.append("medium    none: no Volume with FogMediumAPI, rendering without fog")
    lines.append(f"geometry  {d['geometry']['meshes']} meshes, {d['geometry']['triangles']} triangles")
    for s in d["skipped"]:
        lines.append(f"skipped   {s['path']}: {s['reason']}")
    for s in d["approximated"]:
        lines.append(f"warning   {s['path']}: {s['reason']}")
    return "\n".join(lines)


def render(output, width: int, height: int, result, seconds: float, result_time=None) -> str:
    """`usdfog render`: its final line, for `result` (aovs.FrameResult) written to `output`."""
    if result.stats is None:
        how = f"{result.steps} fixed steps"
    else:
        s = result.stats
        how = (f"{s.describe()} (tolerance {s.tolerance:g}/255, doubling changes "
               f"{s.change:.2g}/255), {s.tiles} tiles x {s.batches} light batches")
    time = "Default" if result_time is None else f"{result_time:g}"
    return f"wrote {output} ({width}x{height} at time {time}, {how}, {seconds:.2f} s)"


def shot(result: dict) -> str:
    """`usdfog batch`: one shot's result (its results-file JSON line) for a person (without --json)."""
    where = f"{result['stage']} (line {result['line']})"
    if "error" in result:
        return f"failed     {where}: exit {result['exit_code']}: {result['error']}"
    if "skipped" in result:
        return f"skipped    {where}: {result['output']} is up to date (--resume)"
    warned = f", {len(result['warnings'])} warnings" if result.get("warnings") else ""
    overridden = result.get("overridden") or []
    kind = "overridden" if overridden else "done      "
    line = (f"{kind} {where}: {result['status']}, objective {result['objective']['final']:.3g} in "
            f"{result['evaluations']} evaluations, {result['seconds']:.1f} s{warned} -> {result['output']}")
    if overridden:
        line += (f"; the shot {result['into']} keeps its own opinion on {', '.join(overridden)} "
                 "(not the fitted value)")
    return line
