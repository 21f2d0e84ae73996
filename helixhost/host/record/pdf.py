"""``record.pdf``: the build record as a quality engineer reads it (reportlab, drawn from ``record.json``'s
dict only, so the PDF says nothing the JSON does not).

Page 1: the build at a glance (identity, the packed disk with each part's serial, the per-part table).
Then: the timeline (state over time, pauses and faults marked, every event with its line and reason), and
per-part fidelity (fired vs estimated binder, lines printed), checks, nozzles out, materials, actions.
Deterministic: ``invariant=1`` (no creation date, a fixed document id), nothing from the time of writing.
"""
from __future__ import annotations

import io
import math

__all__ = ["render_pdf", "require"]


def require() -> None:
    """reportlab is there (the extra ``helixhost[record]``), or MissingExtra saying how to install it."""
    from ...extras import need
    need("reportlab.pdfgen.canvas", "record", "the build record's PDF", "reportlab")

W, H = 595.28, 841.89          # A4, points
M = 40.0
STATE_COLOURS = {"printing": (0.30, 0.69, 0.31), "paused": (1.0, 0.6, 0.0), "interrupted": (0.85, 0.2, 0.2),
                 "queued": (0.75, 0.75, 0.75)}


def _short(u, n=8):
    return (u or "-")[:n]


def _txt(c, x, y, s, size=9, font="Helvetica", colour=(0, 0, 0)):
    c.setFillColorRGB(*colour)
    c.setFont(font, size)
    c.drawString(x, y, str(s))


def _wrap(s, width, font="Helvetica", size=7.5):
    from reportlab.lib.utils import simpleSplit
    return simpleSplit(str(s), font, size, width) or [""]


class _Doc:
    def __init__(self, rec):
        from reportlab.pdfgen import canvas
        self.rec = rec
        self.buf = io.BytesIO()
        self.c = canvas.Canvas(self.buf, pagesize=(W, H), invariant=1, pageCompression=1)
        b = rec["build"]
        self.c.setTitle(f"Build record job {b['job_id']} {b['name']}")
        self.c.setAuthor("helixhost")
        self.c.setSubject(f"build {b['uuid']}")
        self.page = 0
        self.y = H - M

    def new_page(self, title):
        if self.page:
            self.c.showPage()
        self.page += 1
        b = self.rec["build"]
        _txt(self.c, M, H - 28, f"Build record  -  job {b['job_id']} '{b['name']}'  -  build {b['uuid']}", 8,
             colour=(0.35, 0.35, 0.35))
        _txt(self.c, W - M - 40, 22, f"page {self.page}", 8, colour=(0.35, 0.35, 0.35))
        _txt(self.c, M, H - 52, title, 15, "Helvetica-Bold")
        self.y = H - 72

    def need(self, h, title):
        if self.y - h < M + 10:
            self.new_page(title + " (continued)")

    def kv(self, rows, col=150, size=8.5):
        for k, v in rows:
            lines = _wrap(v, W - 2 * M - col, size=size)
            _txt(self.c, M, self.y, k, size, "Helvetica-Bold")
            for i, ln in enumerate(lines):
                _txt(self.c, M + col, self.y - i * (size + 2), ln, size)
            self.y -= (size + 2) * len(lines) + 2

    def table(self, cols, rows, title, size=7.5):
        """cols: [(header, width)]; rows: [[cell text]]."""
        def header():
            self.c.setFillColorRGB(0.9, 0.9, 0.9)
            self.c.rect(M, self.y - 3, sum(w for _, w in cols), size + 5, stroke=0, fill=1)
            x = M
            for h, w in cols:
                _txt(self.c, x + 2, self.y, h, size, "Helvetica-Bold")
                x += w
            self.y -= size + 6
        self.need(3 * (size + 4), title)
        header()
        for r in rows:
            wrapped = [_wrap(cell, w - 4, size=size) for cell, (_, w) in zip(r, cols)]
            h = max(len(x) for x in wrapped) * (size + 2)
            if self.y - h < M + 10:
                self.new_page(title + " (continued)")
                header()
            x = M
            for lines, (_, w) in zip(wrapped, cols):
                for i, ln in enumerate(lines):
                    _txt(self.c, x + 2, self.y - i * (size + 2), ln, size)
                x += w
            self.y -= h + 2
        self.y -= 6

    def done(self) -> bytes:
        self.c.showPage()
        self.c.save()
        return self.buf.getvalue()


def _fmt(v, nd=3):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _disk(d: _Doc, cx, cy, radius):
    """The packed disk seen from above: the printable annulus, each part's footprint and serial."""
    c, rec = d.c, d.rec
    parts = rec["parts"]
    pts = [p for part in parts for p in part["footprint_mm"]]
    r_out = max([math.hypot(*p) for p in pts] + [float(rec["machine"].get("r_max_mm") or 1.0)])
    r_in = float(rec["machine"].get("r_min_mm") or 0.0)
    scale = radius / (r_out * 1.02)
    c.setStrokeColorRGB(0.6, 0.6, 0.6)
    c.setLineWidth(0.6)
    c.setFillColorRGB(0.96, 0.95, 0.92)
    c.circle(cx, cy, radius, stroke=1, fill=1)
    c.setFillColorRGB(1, 1, 1)
    c.circle(cx, cy, r_in * scale, stroke=1, fill=1)
    c.setFillColorRGB(0.35, 0.35, 0.35)
    c.circle(cx, cy, 2, stroke=0, fill=1)
    taken = []
    for part in parts:
        fp = part["footprint_mm"]
        if not fp:
            continue
        col = {"excluded": (0.9, 0.55, 0.55), "printed": (0.70, 0.85, 0.70)}.get(part["status"], (0.85, 0.85, 0.6))
        path = c.beginPath()
        path.moveTo(cx + fp[0][0] * scale, cy + fp[0][1] * scale)
        for x, y in fp[1:]:
            path.lineTo(cx + x * scale, cy + y * scale)
        path.close()
        c.setFillColorRGB(*col)
        c.setStrokeColorRGB(0.2, 0.2, 0.2)
        c.drawPath(path, stroke=1, fill=1)
        mx = sum(p[0] for p in fp) / len(fp)
        my = sum(p[1] for p in fp) / len(fp)
        _txt(c, cx + mx * scale - 4, cy + my * scale - 3, str(part["part"]), 7, "Helvetica-Bold")
        ang = math.atan2(my, mx)
        r_lab = radius + 6
        for t in taken:                          # labels of parts at the same angle: step outwards
            if abs(math.remainder(t[0] - ang, 2 * math.pi)) < 0.06 and abs(t[1] - r_lab) < 1:
                r_lab += 6
        taken.append((ang, r_lab))
        c.saveState()
        c.translate(cx + r_lab * math.cos(ang), cy + r_lab * math.sin(ang))
        flip = math.cos(ang) < 0
        c.rotate(math.degrees(ang) + (180 if flip else 0))
        c.setFont("Helvetica", 6.5)
        c.setFillColorRGB(0, 0, 0)
        label = f"{part['part']}: {part['serial'] or '-'}" + ("  (excluded)" if part["status"] == "excluded" else "")
        if flip:
            c.drawRightString(0, -2, label)
        else:
            c.drawString(0, -2, label)
        c.restoreState()
    for i, ln in enumerate(("seen from above: +x right, +y up", f"printable annulus r {r_in:.0f}..{r_out:.0f} mm",
                            "green printed, red excluded, yellow other")):
        _txt(c, M, cy - radius - 70 - 9 * i, ln, 7, colour=(0.3, 0.3, 0.3))


def _page1(d: _Doc):
    rec = d.rec
    b, m, dr, op, t = rec["build"], rec["machine"], rec["driver"], rec["operator"], rec["times"]
    d.new_page(f"Build record: job {b['job_id']} '{b['name']}'  ({b['state']})")
    d.kv([("Build UUID", f"{b['uuid']}  ({b['uuid_source']})"),
          ("Machine", f"{m['name']}, profile {m['profile']} sha256 {m['profile_sha256']}"),
          ("Host", f"{rec['host']['software']} {rec['host']['version']}"),
          ("Driver", f"firmware {dr.get('firmware') or '-'}, protocol {dr.get('protocol') or '-'}"
                     + (f" ({dr['why']})" if dr.get("why") else "")),
          ("Operator", f"{op['started_by'] or '-'} ({op['role'] or '-'}); {op['source']}"),
          ("Queued / started / ended", f"{t['queued'] or '-'}  /  {t['started'] or '-'}  /  {t['finished'] or '-'}"),
          ("Job file", f"{b['file']}  sha256 {b['file_sha256'] or '-'}"),
          ("Binder", f"fired {_fmt(rec['binder']['fired_ml'], 4)} ml ({_fmt(rec['binder']['drops_fired'])} drops) "
                     f"vs estimate {_fmt(rec['binder']['estimate_ml'], 4)} ml")])
    radius, ring = 90.0, 105.0           # the serials stand radially outside the disk, in the ring
    _disk(d, W / 2, d.y - radius - ring, radius)
    d.y -= 2 * (radius + ring) + 4
    rows = [[p["part"], p["serial"] or "-", _short(p["uuid"]), p["status"]
             + (f" from line {p['excluded_from_line']}" if p["excluded_from_line"] is not None else ""),
             _fmt(p["binder_ml_fired"], 4), _fmt(p["binder_ml_estimate"], 4), _fmt(p["binder_fired_vs_estimate"], 4),
             (p["mark"] or {}).get("face", "-")] for p in rec["parts"]]
    d.table([("#", 22), ("serial", 150), ("uuid", 50), ("status", 95), ("binder ml", 55), ("estimate ml", 58),
             ("fired/est", 48), ("mark", 36)], rows, "Parts")
    d.need(20, "Parts")
    for ln in _wrap("binder ml: fired, from the drops the driver confirmed (the fired ledger); estimate: the part as "
                    "designed (planning.estimate, before any mark is cut: a marked part fires less by the mark's "
                    "recesses); status from the job's state and its exclusions.", W - 2 * M, size=7):
        _txt(d.c, M, d.y, ln, 7, colour=(0.3, 0.3, 0.3))
        d.y -= 9


def _timeline(d: _Doc):
    rec = d.rec
    d.new_page("Timeline")
    evs = rec["events"]
    ts = [e["t"] for e in evs]
    if not ts:
        d.kv([("Events", "none recorded")])
        return
    starts = [e["t"] for e in evs if e["kind"] == "start"]
    t0, t1 = (min(starts) if starts else min(ts)), max(ts)      # the build, from its first start to its end
    span = max(t1 - t0, 1e-6)
    x0, x1 = M + 60, W - M
    y = d.y - 20
    state, since = "queued", t0
    segs = []
    for e in evs:
        if e.get("state"):
            segs.append((since, e["t"], state))
            state, since = e["state"], e["t"]
    segs.append((since, t1, state))
    c = d.c
    _txt(c, M, y + 4, "state", 8, "Helvetica-Bold")
    for a, bb, s in segs:
        if bb <= a and s not in STATE_COLOURS:
            continue
        c.setFillColorRGB(*STATE_COLOURS.get(s, (0.55, 0.55, 0.8)))
        xa = x0 + (a - t0) / span * (x1 - x0)
        c.rect(xa, y, max(0.8, (bb - a) / span * (x1 - x0)), 16, stroke=0, fill=1)
    marks = {"pause": (0.85, 0.35, 0.0), "fault": (0.8, 0.1, 0.1), "exclude": (0.2, 0.2, 0.8),
             "interrupted": (0.6, 0.0, 0.0), "failure": (0.6, 0.0, 0.0), "abort": (0.6, 0.0, 0.0)}
    row = 0
    for e in evs:
        if e["kind"] in marks and e["t"] >= t0:
            x = x0 + (e["t"] - t0) / span * (x1 - x0)
            c.setStrokeColorRGB(*marks[e["kind"]])
            c.setLineWidth(1.0)
            c.line(x, y - 4, x, y + 20 + 8 * row)
            if e["kind"] != "fault":
                _txt(c, x + 1, y + 20 + 8 * row, e["kind"] + (f" {e['line']}" if e["line"] is not None else ""), 6,
                     colour=marks[e["kind"]])
                row = (row + 1) % 3
    c.setStrokeColorRGB(0, 0, 0)
    _txt(c, x0, y - 14, next((e["time"] for e in evs if e["t"] >= t0), evs[0]["time"]), 7)
    c.drawRightString(x1, y - 14, f"{evs[-1]['time']}   ({span:.1f} s)")
    lx = x0
    for s, col in STATE_COLOURS.items():
        c.setFillColorRGB(*col)
        c.rect(lx, y - 30, 8, 8, stroke=0, fill=1)
        _txt(c, lx + 11, y - 29, s, 7)
        lx += 70
    _txt(c, lx, y - 29, "marks: pause (line), fault (red), exclude (blue)", 7)
    d.y = y - 50
    rows = [[e["time"], e["kind"], _fmt(e["line"]), e["reason"] or "-"] for e in evs]
    d.table([("time (UTC)", 110), ("event", 60), ("line", 55), ("reason", W - 2 * M - 225)], rows, "Timeline")


def _fidelity(d: _Doc):
    rec = d.rec
    d.new_page("Per-part fidelity")
    c = d.c
    parts = rec["parts"]
    bw = (W - 2 * M - 60) / max(1, len(parts))
    base, hh = d.y - 130, 110
    _txt(c, M, d.y - 6, "fired binder / estimate (bars), lines printed (line); 1.0 = as estimated", 8)
    c.setStrokeColorRGB(0.5, 0.5, 0.5)
    c.line(M + 40, base, W - M, base)
    c.line(M + 40, base + hh / 1.2, W - M, base + hh / 1.2)
    _txt(c, M, base + hh / 1.2 - 3, "1.0", 7)
    _txt(c, M, base - 3, "0", 7)
    for i, p in enumerate(parts):
        x = M + 45 + i * bw
        v = p["binder_fired_vs_estimate"]
        if v is not None:
            c.setFillColorRGB(0.35, 0.55, 0.8)
            c.rect(x, base, bw * 0.6, min(v, 1.2) / 1.2 * hh, stroke=0, fill=1)
        f = p["printed_fraction_of_lines"]
        c.setStrokeColorRGB(0.1, 0.1, 0.1)
        c.line(x, base + f / 1.2 * hh, x + bw * 0.6, base + f / 1.2 * hh)
        if len(parts) <= 40:
            _txt(c, x, base - 10, str(p["part"]), 6)
    d.y = base - 26
    rows = [[p["part"], p["serial"] or "-", _fmt(p["drops_fired"]), _fmt(p["binder_ml_fired"], 5),
             _fmt(p["binder_ml_estimate"], 5), _fmt(p["binder_fired_vs_estimate"], 4),
             _fmt(p["printed_fraction_of_lines"], 4), _fmt(p["volume_mm3"], 1), _fmt(p["sliced_mm3"], 1)]
            for p in parts]
    d.table([("#", 22), ("serial", 140), ("drops", 52), ("binder ml", 50), ("est. ml", 50), ("fired/est", 45),
             ("lines", 40), ("model mm3", 48), ("sliced mm3", 48)], rows, "Per-part fidelity")
    ch, mat = rec["checks"], rec["materials"]
    nc, cal = ch.get("last_nozzle_check"), ch.get("last_calibration")
    d.need(60, "Checks")
    d.kv([("Last nozzle check", f"{nc['time']} (nozzles out: {nc.get('nozzles_out')})" if nc else "none recorded"),
          ("Last calibration", f"{cal['time']} ({cal['kind']})" if cal else "none recorded"),
          ("Nozzles out", ", ".join(map(str, rec["nozzles_out"]["profile"])) or "none (profile's nozzles_out)"),
          ("Lines", f"fired {_fmt(rec['lines']['fired'])} of {_fmt(rec['lines']['total'])}, last fired "
                    f"{_fmt(rec['lines']['last_fired'])}")])
    if mat.get("available"):
        rows = [["used", u["kind"], u["lot"] or "-", f"{u['used']:.4f} {u['unit'] or ''}", "-"] for u in mat["used"]]
        rows += [["at start", x["kind"], x["lot"] or "-", "-", "-"] for x in mat["lots_at_start"]]
        rows += [[f"loaded {x['time']}", x["kind"], x["lot"] or "-", f"{x['amount']}", x["by"] or "-"]
                 for x in mat["loaded_during_build"]]
        d.table([("materials", 130), ("kind", 60), ("lot", 140), ("amount", 90), ("by", 95)],
                rows or [["none recorded", "-", "-", "-", "-"]], "Materials")
    else:
        d.kv([("Materials", mat.get("why", "-"))])
    if rec["actions"]:
        d.table([("time (UTC)", 110), ("who", 80), ("role", 55), ("action", 220), ("status", 50)],
                [[a["time"], a["who"] or "-", a["role"] or "-", a["action"], a["status"]] for a in rec["actions"]],
                "Operator actions")


def render_pdf(rec: dict) -> bytes:
    require()
    d = _Doc(rec)
    _page1(d)
    _timeline(d)
    _fidelity(d)
    return d.done()
