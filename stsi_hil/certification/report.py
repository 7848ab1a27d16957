"""Certification report: one self-contained HTML page (plots embedded as base64 PNG), the
same facts as JSON (schema ``report.schema.json`` next to this module, documented in
docs/certification.md) and a PDF printed from the page by headless Chromium.

The page starts with the report identifier, the verdict and — on a simulated device — a
SIMULATED DEVICE mark (also on every printed page), then the traceability block (lab,
operator, approver, test date, software and commit, device and the identity it reported,
transducers and their calibration, test conditions, decision rule), the criteria with
their uncertainty and conformity, the steps, the inputs with their SHA-256, the figures,
and an end-of-report line. Printed pages carry the report identifier and "page x of y"
(CSS ``@page`` margin boxes). Paths are relative to the report folder.
"""

from __future__ import annotations

import base64
import html
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from stsi_hil.certification import plots
from stsi_hil.io import OutputError, atomic_path, atomic_write, json_default

__all__ = ["write_report", "figures", "write_pdf", "find_chromium", "SCHEMA_PATH"]

#: the JSON Schema the JSON report validates against
SCHEMA_PATH = Path(__file__).with_name("report.schema.json")

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Arial,sans-serif;margin:2em auto;
max-width:62em;color:#111;line-height:1.35}
h1{font-size:1.45em;margin-bottom:.2em}h2{font-size:1.12em;border-bottom:1px solid #bbb;
margin-top:1.4em}
table{border-collapse:collapse;width:100%;font-size:.84em;margin:.5em 0}
th,td{border:1px solid #bbb;padding:.22em .4em;text-align:left;vertical-align:top}
th{background:#eee}td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
td.hash{font-family:ui-monospace,monospace;font-size:.85em;word-break:break-all}
.PASS{color:#05660f;font-weight:bold}.FAIL,.LAPSED{color:#a00;font-weight:bold}
.NOTRUN,.ERROR,.NOTJUDGED,.waived{color:#8a5a00;font-weight:bold}
.warn{color:#8a5a00}
.verdict{font-size:1.35em;padding:.3em .6em;border:2px solid currentColor;display:inline-block}
.simulated{background:#b00020;color:#fff;font-weight:bold;font-size:1.3em;padding:.45em .8em;
letter-spacing:.06em;margin:.4em 0;border-radius:3px}
.reportid{font-family:ui-monospace,monospace}
figure{margin:1em 0;text-align:center;break-inside:avoid}figure img{max-width:100%}
figcaption{font-size:.85em;color:#333}
dl.meta{display:grid;grid-template-columns:max-content 1fr;gap:.1em 1em;font-size:.88em}
dl.meta dt{font-weight:bold}dl.meta dd{margin:0;word-break:break-word}
.end{margin-top:2em;text-align:center;font-weight:bold;border-top:2px solid #111;padding-top:.4em}
@media print{body{margin:0;max-width:none;font-size:9.5pt}
h2,h3{break-after:avoid}tr,dl.meta{break-inside:avoid}
a{color:inherit;text-decoration:none}}
"""


def _page_css(report_id: str, simulated: bool) -> str:
    """@page rules: report ID top left, SIMULATED DEVICE top right, page x of y below."""
    rid = report_id.replace('"', "")
    sim = (
        '@top-right{content:"SIMULATED DEVICE";color:#b00020;font-weight:bold;font-size:10pt}'
        if simulated
        else ""
    )
    return (
        "@page{size:A4;margin:18mm 14mm 18mm 14mm;"
        f'@top-left{{content:"Report {rid}";font-size:8pt;color:#333}}'
        f"{sim}"
        '@bottom-right{content:"Page " counter(page) " of " counter(pages);font-size:8pt}'
        '@bottom-left{content:"stsi-hil certification report";font-size:8pt;color:#555}}'
    )


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "—"
    return f"{v:.{digits}g}"


def _unit(u: str) -> str:
    return "(ratio)" if u == "1" else u


def _cls(outcome: str) -> str:
    return outcome.replace(" ", "")


def figures(result, folder: Path) -> list[tuple[str, str, Path]]:
    """Write the report's figures as PNG into ``folder``: (id, caption, path) each."""
    out = []
    floor = result.profile.coherence_floor
    by_step = {}
    for o in result.outcomes:
        by_step.setdefault(o.step, []).append(o)
    for s in result.steps:
        d = s.data
        if d is None:
            continue
        mine = by_step.get(s.name, [])
        if d.frf is not None:
            res = (
                float(d.frf.frequency_hz[1] - d.frf.frequency_hz[0])
                if len(d.frf.frequency_hz) > 1
                else 0.5
            )
            band = plots.excitation_band(d.reference, d.fs, res)
            fk = [o for o in mine if o.kind in _FRF_KINDS and o.outcome != "NOT RUN"]
            path = plots.frf_figure(s, fk, floor, band, folder / f"frf-{s.name}.png")
            out.append(
                (
                    f"frf-{s.name}",
                    f"Measured FRF, step {s.name}: {band[0]:g}–{band[1]:g} Hz, the band the "
                    f"demand excites (its PSD within 40 dB of its peak); grey: lines below "
                    f"γ² = {floor:g}, masked from the criteria; red dashed: limits; blue: "
                    "measured value with its 95 % interval",
                    path,
                )
            )
        channels = {}
        for o in mine:
            if o.kind.startswith("replay") or o.kind == "spectrum_match":
                ch = o.data.get("channel") or (
                    "displacement" if o.kind == "replay_delay" else "acceleration"
                )
                channels.setdefault(ch, []).append(o.name)
        for ch, names in channels.items():
            path = plots.replay_figure(s, ch, names, folder / f"replay-{s.name}-{ch}.png")
            out.append(
                (
                    f"replay-{s.name}-{ch}",
                    f"Replay, step {s.name}: demanded and achieved {ch}, the channel judged by "
                    + ", ".join(names),
                    path,
                )
            )
    for o in result.outcomes:
        if o.kind == "spectrum_match" and "trs" in o.data:
            path = plots.spectrum_figure(o, folder / f"spectrum-{_slug(o.name)}.png")
            out.append(
                (
                    f"spectrum-{_slug(o.name)}",
                    f"Response spectra, criterion {o.name}: TRS with its 95 % interval against "
                    "the RRS and the rule's tolerance band",
                    path,
                )
            )
    return out


_FRF_KINDS = ("bandwidth_3db", "flatness", "phase_lag", "out_of_phase", "coherence", "notch_depth")


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-")


def _limit_text(m: dict) -> str:
    lim, acc = m["limit"], m["acceptance"]
    if lim["min"] is None and lim["max"] is None:
        return "recorded"
    parts = []
    if lim["min"] is not None:
        parts.append(f"≥ {_fmt(lim['min'])}")
    if lim["max"] is not None:
        parts.append(f"≤ {_fmt(lim['max'])}")
    text = ", ".join(parts)
    if (acc["min"], acc["max"]) != (lim["min"], lim["max"]):
        g = [
            f"≥ {_fmt(acc['min'])}" if acc["min"] is not None else "",
            f"≤ {_fmt(acc['max'])}" if acc["max"] is not None else "",
        ]
        text += " (guard band: accept " + ", ".join(x for x in g if x) + ")"
    return text


def _criteria_rows(summary: dict) -> list[str]:
    """One row per criterion; a criterion's measurands one line each within its cells."""
    e = html.escape
    rows = []
    for c in summary["criteria"]:
        cells = {k: [] for k in ("q", "v", "unit", "u", "ci", "lim")}
        for m in c["measurands"]:
            u = m["uncertainty"]
            cells["q"].append(e(m["quantity"]))
            cells["v"].append(_fmt(m["value"]))
            cells["unit"].append(e(_unit(m["unit"])))
            cells["u"].append(_fmt(u["standard"], 2) if u else "—")
            cells["ci"].append(
                f"[{_fmt(u['interval_95'][0])}, {_fmt(u['interval_95'][1])}]"
                if u
                else "<small>" + e(m["uncertainty_note"] or "—") + "</small>"
            )
            cells["lim"].append(e(_limit_text(m)))
        j = {k: "<br>".join(v) for k, v in cells.items()}
        rows.append(
            f"<tr><td>{e(c['name'])}<br><small>{e(c['step'])} · {e(c['kind'])}</small></td>"
            f"<td>{j['q']}</td><td class=num>{j['v']}</td><td>{j['unit']}</td>"
            f"<td class=num>{j['u']}</td><td class=num>{j['ci']}</td><td>{j['lim']}</td>"
            f"<td class={_cls(c['outcome'])}>{c['outcome']}<br><small>{e(c['conformity'])}</small></td>"
            f"<td><small>{e(c['detail'])}"
            + (f"<br>basis: {e(c['basis'])}" if c["basis"] else "")
            + "</small></td></tr>"
        )
    return rows


def _meta(pairs) -> str:
    e = html.escape
    return "<dl class=meta>" + "".join(f"<dt>{e(k)}</dt><dd>{v}</dd>" for k, v in pairs) + "</dl>"


def _traceability_rows(summary: dict) -> list[tuple[str, str]]:
    """The report's traceability table (ISO/IEC 17025 §7.8): label, escaped HTML value;
    what the certification profile does not state is flagged, not left blank."""
    e = html.escape
    t = summary["traceability"]
    sim = summary["simulated"]
    dev = t["device"]
    sw = t["software"]
    missing = "<span class=warn>not stated</span>"
    commit = (
        f"{sw['commit']}" + (" (with uncommitted changes)" if sw.get("modified") else "")
        if sw.get("commit")
        else "not available (not a git checkout)"
    )
    ident = "; ".join(f"{k} {val}" for k, val in dev["identity"].items() if k != "nodes")
    for n in dev["identity"].get("nodes", []):
        ident += "; node " + ", ".join(f"{k} {val}" for k, val in n.items())
    return [
        ("Laboratory", e(t.get("laboratory") or "") or missing),
        ("Address", e(t.get("address") or "") or missing),
        ("Location of the test", e(t.get("location") or "") or missing),
        ("Customer", e(t.get("customer") or "") or missing),
        (
            "Item tested",
            e(
                t.get("item")
                or f"{summary['table']} table, specimen {summary['specimen'] or 'bare table'}"
            ),
        ),
        (
            "Method",
            e(
                t.get("method")
                or f"certification profile {summary['profile']} ({summary['profile_file']})"
            ),
        ),
        ("Test date", e(t["test_date"])),
        ("Run (UTC)", f"{e(summary['started_utc'])} to {e(summary['finished_utc'])}"),
        ("Operator", e(t.get("operator") or "") or missing),
        (
            "Approved by",
            e(t.get("approver") or "")
            or "<span class=warn>not stated: this report is not authorized "
            "(ISO/IEC 17025 §7.8.2.1 o)</span>",
        ),
        ("Software", f"{e(sw['name'])} {e(sw['version'])}, commit {e(commit)}"),
        ("Device", e(dev["url"]) + (" <b class=FAIL>(SIMULATED)</b>" if sim else "")),
        ("Device identity (as reported)", e(ident) or missing),
        (
            "Decision rule",
            e(
                f"{t['decision_rule']['text']} ({t['decision_rule']['reference']}); "
                f"FRF lines with γ² < {t['decision_rule']['coherence_floor']:g} masked"
            ),
        ),
    ]


def _html(summary: dict, embedded) -> str:
    e = html.escape
    t = summary["traceability"]
    v = summary["verdict"]
    c = summary["counts"]
    sim = summary["simulated"]
    dev = t["device"]
    page = [
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8>",
        f"<title>{e(t['title'])} {e(summary['report_id'])}: {v}</title>",
        f"<style>{_CSS}{_page_css(summary['report_id'], sim)}</style></head><body>",
    ]
    if sim:
        page.append(
            f"<div class=simulated id=simulated>SIMULATED DEVICE — {e(dev['simulated_reason'])}. "
            "These results are of a simulation, not of physical hardware.</div>"
        )
    page += [
        f"<h1>{e(t['title'])}: {e(summary['profile'])}</h1>",
        f"<p>Report <span class=reportid id=report-id>{e(summary['report_id'])}</span></p>",
        f"<p id=verdict class='verdict {_cls(v)}'>Verdict: {v}</p>",
        f"<p>{c['PASS']} passed, {c['FAIL']} failed, {c['NOT RUN']} not run of "
        f"{len(summary['criteria'])} criteria"
        + (
            f"; within the uncertainty of a limit: {e(', '.join(summary['within_uncertainty']))}"
            if summary["within_uncertainty"]
            else ""
        )
        + ". The results relate only to the item tested.</p>",
        "<h2>Traceability</h2>",
        _meta(_traceability_rows(summary)),
        "<h3>Transducers</h3>",
        _transducers(t),
        "<h3>Test conditions</h3>",
        _conditions(t["conditions"]),
        "<h2>Criteria</h2>",
        "<table id=criteria><thead><tr><th>Criterion</th><th>Measurand</th><th>Value</th>"
        "<th>Unit</th><th>u (standard)</th><th>95 % interval</th><th>Limit</th>"
        "<th>Outcome</th><th>Detail</th></tr></thead><tbody>",
        *_criteria_rows(summary),
        "</tbody></table>",
        "<h2>Steps and run files</h2><table id=steps><thead><tr><th>Step</th><th>Test profile</th>"
        "<th>Specimen</th><th>Status</th><th>Run file (HDF5)</th><th>Message</th></tr></thead><tbody>",
    ]
    for s in summary["steps"]:
        page.append(
            f"<tr><td>{e(s['name'])}</td><td>{e(s['test'])}</td><td>{e(str(s['specimen'] or 'bare'))}</td>"
            f"<td class={_cls(s['status'])}>{e(s['status'])}</td>"
            f"<td>{e(str(s['run_file'] or '—'))}</td><td>{e(s['message'])}</td></tr>"
        )
    page.append("</tbody></table>")
    page.append(
        "<h2>Inputs</h2><table id=inputs><thead><tr><th>Role</th><th>File</th>"
        "<th>SHA-256</th></tr></thead><tbody>"
    )
    for f in t["inputs"]:
        page.append(
            f"<tr><td>{e(f['role'])}</td><td>{e(f['path'] or f['label'])}</td>"
            f"<td class=hash>{e(f['sha256'])}</td></tr>"
        )
    page.append("</tbody></table><h2>Figures</h2>")
    for fid, cap, b64 in embedded:
        page.append(
            f"<figure id='{e(fid)}'><img alt='{e(cap)}' src='data:image/png;base64,{b64}'>"
            f"<figcaption>{e(cap)}</figcaption></figure>"
        )
    if not embedded:
        page.append("<p>No step produced data to plot.</p>")
    page.append(
        f"<p class=end id=end>End of report {e(summary['report_id'])}. "
        "Not to be reproduced except in full without the laboratory's approval.</p>"
    )
    page.append("</body></html>")
    return "\n".join(page)


def _transducers(t: dict) -> str:
    e = html.escape
    rows = t["transducers"]
    if not rows:
        return (
            f"<p class=warn>No transducers declared in the table profile "
            f"({e(t['transducer_source'])}): the measurements' traceability is not shown.</p>"
        )
    out = [
        f"<p>From {e(t['transducer_source'])}"
        + (
            "; not judged on a simulated device (its channels are the simulator's own)"
            if t["device"]["simulated"]
            else ""
        )
        + ".</p><table id=transducers><thead><tr><th>ID</th><th>Channel</th><th>Description</th>"
        "<th>Serial</th><th>Calibrated</th><th>Due</th><th>Certificate</th><th>U (k=2)</th>"
        "<th>Status</th></tr></thead><tbody>"
    ]
    for r in rows:
        u = r.get("calibration_uncertainty")
        out.append(
            f"<tr><td>{e(r['id'])}</td><td>{e(r['channel'])}</td><td>{e(r.get('description', ''))}</td>"
            f"<td>{e(r.get('serial', ''))}</td><td>{e(r.get('calibrated', '—'))}</td>"
            f"<td>{e(r['calibration_due'])}</td><td>{e(r.get('certificate', ''))}</td>"
            f"<td class=num>{'' if u is None else f'{u:g} %'}</td>"
            f"<td class={_cls(r['status'] if r['outcome'] != 'NOT JUDGED' else 'NOT JUDGED')}>"
            f"{e(r['status'])}{'' if r['outcome'] != 'NOT JUDGED' else ' (not judged)'}"
            + (f"<br><small>waiver: {e(r['waiver'])}</small>" if r.get("waiver") else "")
            + "</td></tr>"
        )
    out.append("</tbody></table>")
    return "".join(out)


def _conditions(c: dict) -> str:
    e = html.escape
    rows = [
        ("Supply pressure", c["supply_pressure"]["note"]),
        ("Oil temperature", c["oil_temperature"]["note"]),
    ]
    d = c.get("declared_supply_pressure")
    rows.append(
        (
            "Declared supply pressure",
            f"{d['value'] / 1e6:.4g} MPa ({d['source']}, not measured)" if d else "not declared",
        )
    )
    for p in c["peak_load_pressure"]:
        rows.append((f"Peak load pressure, {p['step']}", f"{p['value'] / 1e6:.4g} MPa (measured)"))
    return _meta([(k, e(v)) for k, v in rows])


def write_report(result, folder: str | Path, *, pdf: bool | None = None) -> dict[str, Path]:
    """Write ``certification.html``, ``certification.json`` and, when a Chromium is found
    (or ``pdf`` is True), ``certification.pdf`` into ``folder``.

    Returns
    -------
    dict
        ``{"html": path, "json": path[, "pdf": path]}``.

    Raises
    ------
    OutputError
        ``pdf`` is True and no Chromium is found, or printing fails.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    summary = result.as_dict(base=folder)
    with tempfile.TemporaryDirectory() as tmp:
        figs = figures(result, Path(tmp))
        embedded = [
            (fid, cap, base64.b64encode(p.read_bytes()).decode("ascii")) for fid, cap, p in figs
        ]
    summary["figures"] = [fid for fid, _, _ in embedded]
    paths = {"html": folder / "certification.html", "json": folder / "certification.json"}
    with atomic_write(paths["html"]) as fh:
        fh.write(_html(summary, embedded))
    chromium = find_chromium()
    if pdf or (pdf is None and chromium):
        paths["pdf"] = write_pdf(paths["html"], folder / "certification.pdf")
        summary["pdf"] = "certification.pdf"
    else:
        summary["pdf"] = None
    with atomic_write(paths["json"]) as fh:
        json.dump(summary, fh, indent=2, default=json_default)
        fh.write("\n")
    return paths


def find_chromium() -> str | None:
    """The headless Chromium to print with: ``$STSI_CHROMIUM``, else the first of
    chromium, chromium-browser, google-chrome on PATH."""
    env = os.environ.get("STSI_CHROMIUM")
    if env:
        return env
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def write_pdf(html_path: str | Path, pdf_path: str | Path, *, timeout: float = 180.0) -> Path:
    """Print a page to PDF with headless Chromium (no network, a throw-away profile, no
    browser header or footer: the page's own @page boxes number the pages)."""
    exe = find_chromium()
    if exe is None:
        raise OutputError("no Chromium found to print the PDF (apt-get install chromium)")
    pdf_path = Path(pdf_path)
    with tempfile.TemporaryDirectory() as profile, atomic_path(pdf_path) as tmp:
        args = [
            exe,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={profile}",
            "--no-pdf-header-footer",
            f"--print-to-pdf={tmp}",
            Path(html_path).resolve().as_uri(),
        ]
        try:
            p = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
        except (OSError, subprocess.TimeoutExpired) as err:
            raise OutputError(f"{pdf_path}: Chromium could not print the report: {err}") from None
        if not Path(tmp).is_file() or Path(tmp).stat().st_size == 0:
            last = (p.stderr.strip().splitlines() or ["no output"])[-1]
            raise OutputError(f"{pdf_path}: Chromium wrote no PDF (exit {p.returncode}): {last}")
    return pdf_path
