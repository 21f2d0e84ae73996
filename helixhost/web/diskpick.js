/* helixhost dashboard: point at a part on the live disk, click to exclude it (issue 13).
 *
 * Loaded after app.js; uses its state (window.helixDashboard: status, role, machine) and helpers (lib.api,
 * lib.excludePart), and draws through its disk hook (S.diskOverlay, called as the disk picture is drawn).
 * Route: GET /api/jobs/{id}/partmap.png?rev=N: a part-label image on exactly the grid of the disk picture
 * (part index = R * 256 + G, 0 = none; helixhost/host/partmap.py), fetched once per revolution while a job of
 * several parts prints.  The part under the pointer is highlighted and named; a click asks for confirmation
 * (naming the part) and calls POST /api/jobs/{id}/exclude (operator or admin; the daemon refuses a viewer).
 */
(() => {
  'use strict';
  const S = window.helixDashboard;
  if (!S || !S.lib) return;
  const { api } = S.lib;
  const RANK = { viewer: 0, operator: 1, admin: 2 };
  const ACTIVE = new Set(['printing', 'paused', 'starting', 'pausing', 'resuming']);
  const canvas = document.getElementById('disk-canvas');
  const D = S.diskPick = { map: null, busy: false, hover: 0, overlay: null, overlayKey: '', failedKey: '', lastTry: 0 };

  const hint = document.createElement('div');
  hint.id = 'disk-hint';
  hint.className = 'small muted';
  hint.hidden = true;
  canvas.closest('.disk-wrap').after(hint);

  const parts = () => (S.status && Array.isArray(S.status.parts) ? S.status.parts : []);
  const jobActive = () => !!S.status && S.status.job_id !== null && S.status.job_id !== undefined &&
    ACTIVE.has(String(S.status.state || '').toLowerCase()) && parts().length > 1;
  const mayExclude = () => (RANK[S.role] ?? -1) >= 1;
  const excluded = (p) => p && p.excluded_from !== null && p.excluded_from !== undefined;

  async function loadMap() {
    if (!jobActive() || D.busy || !S.key) return;
    const st = S.status;
    const rev = typeof st.revolution_abs === 'number' ? st.revolution_abs : null;
    if (rev === null || rev < 0) return;          // before the first revolution (the arm backs off at start)
    const key = `${st.job_id}:${rev}`;
    if (D.map && D.map.key === key) return;
    if (D.failedKey === key && performance.now() - D.lastTry < 5000) return;
    D.busy = true; D.lastTry = performance.now();
    try {
      const blob = await api('GET', `/api/jobs/${encodeURIComponent(st.job_id)}/partmap.png?rev=${rev}`, { blob: true });
      const bmp = await createImageBitmap(blob, { colorSpaceConversion: 'none', premultiplyAlpha: 'none' });
      const c = document.createElement('canvas');
      c.width = bmp.width; c.height = bmp.height;
      const cx = c.getContext('2d', { willReadFrequently: true });
      cx.drawImage(bmp, 0, 0);
      const px = cx.getImageData(0, 0, c.width, c.height).data;
      const labels = new Uint16Array(c.width * c.height);
      for (let i = 0; i < labels.length; i++) labels[i] = px[4 * i] * 256 + px[4 * i + 1];
      if (bmp.close) bmp.close();
      D.map = { key, job: st.job_id, rev, size: c.width, labels };
      D.overlayKey = '';
      D.failedKey = '';
      canvas.dataset.partmapRev = String(rev);
    } catch (e) {
      D.failedKey = key;
    } finally {
      D.busy = false;
    }
  }

  // canvas pixel -> disk picture pixel: app.js draws the picture into the square (cx - R, cy - R, 2R, 2R)
  function partAt(ev) {
    if (!D.map || !jobActive() || D.map.job !== S.status.job_id) return 0;
    const r = canvas.getBoundingClientRect();
    const x = (ev.clientX - r.left) * canvas.width / r.width, y = (ev.clientY - r.top) * canvas.height / r.height;
    const W = canvas.width, H = canvas.height, R = Math.min(W, H) / 2 - 2;
    const n = D.map.size;
    const col = Math.floor((x - (W / 2 - R)) / (2 * R) * n), row = Math.floor((y - (H / 2 - R)) / (2 * R) * n);
    if (col < 0 || row < 0 || col >= n || row >= n) return 0;
    return D.map.labels[row * n + col];
  }
  const partByIndex = (i) => parts().find((p) => p.index === i);

  function setHover(i) {
    if (i === D.hover) return;
    D.hover = i;
    const p = partByIndex(i);
    canvas.dataset.hoverPart = p ? String(i) : '';
    canvas.style.cursor = p && !excluded(p) && mayExclude() ? 'pointer' : '';
    canvas.title = p ? `${p.index}. ${p.label}` + (excluded(p) ? ' (excluded)' : mayExclude() ? ': click to exclude' : '') : '';
    showHint();
  }
  function showHint() {
    const p = partByIndex(D.hover);
    hint.hidden = !jobActive();
    if (!jobActive()) return;
    hint.textContent = p
      ? `Part ${p.index}: ${p.label}` + (excluded(p) ? ` (excluded from line ${p.excluded_from})`
        : mayExclude() ? ' (click to exclude it)' : ' (excluding a part needs an operator key)')
      : 'Point at a part on the disk to see which it is' + (mayExclude() ? '; click it to exclude it.' : '.');
  }

  canvas.addEventListener('mousemove', (ev) => setHover(partAt(ev)));
  canvas.addEventListener('mouseleave', () => setHover(0));
  canvas.addEventListener('click', async (ev) => {
    const i = partAt(ev);
    const p = partByIndex(i);
    setHover(i);
    if (!p || excluded(p) || !mayExclude() || !S.lib.excludePart) return;
    await S.lib.excludePart(S.status.job_id, p);
  });

  // drawn by app.js right after the disk picture: every part faintly (blue: where to point), the hovered one
  // amber, the excluded ones red
  S.diskOverlay = (ctx, g) => {
    if (!D.map || !jobActive() || D.map.job !== S.status.job_id) return;
    const ex = parts().filter(excluded).map((p) => p.index);
    const key = `${D.map.key}|${D.hover}|${ex.join(',')}`;
    if (D.overlayKey !== key) {
      const n = D.map.size, c = D.overlay || document.createElement('canvas');
      c.width = n; c.height = n;
      const cx = c.getContext('2d');
      const img = cx.createImageData(n, n), px = img.data, lab = D.map.labels, exs = new Set(ex);
      for (let i = 0; i < lab.length; i++) {
        const v = lab[i];
        if (!v) continue;
        if (v === D.hover && !exs.has(v)) { px[4 * i] = 245; px[4 * i + 1] = 158; px[4 * i + 2] = 11; px[4 * i + 3] = 190; }
        else if (exs.has(v)) { px[4 * i] = 220; px[4 * i + 1] = 38; px[4 * i + 2] = 38; px[4 * i + 3] = v === D.hover ? 200 : 120; }
        else { px[4 * i] = 96; px[4 * i + 1] = 165; px[4 * i + 2] = 250; px[4 * i + 3] = 56; }   // every part, faintly
      }
      cx.putImageData(img, 0, 0);
      D.overlay = c; D.overlayKey = key;
    }
    ctx.save();
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(D.overlay, g.cx - g.R, g.cy - g.R, 2 * g.R, 2 * g.R);
    ctx.restore();
  };

  setInterval(() => {
    if (!jobActive()) { if (D.map) { D.map = null; setHover(0); } hint.hidden = true; return; }
    loadMap();
    showHint();
  }, 250);
  document.addEventListener('helix:logout', () => { D.map = null; D.hover = 0; hint.hidden = true; });
})();
