/* helixhost dashboard: build planning (issue 13) and calibration (issue 14).
 *
 * Loaded after app.js; uses its helpers (window.helixDashboard.lib) and its events:
 *   helix:role   {name, role}  -> hide what the key's role may not use (the daemon refuses it anyway)
 *   helix:jobs   [jobs]        -> an Estimate button (and the figures once asked) on every queued job card
 *   helix:logout               -> forget what was shown
 * Routes: POST /api/jobs/pack ("background": true), GET|DELETE /api/jobs/pack/{task}, POST /api/jobs, GET /api/jobs/{id}/estimate, GET /api/files,
 *         POST /api/calibration/{kind}, GET /api/calibration/{kind}/sheet.png,
 *         POST /api/calibration/apply/{kind} {"readings": {...}, "write": false|true}
 */
(() => {
  'use strict';
  const S = window.helixDashboard;
  if (!S || !S.lib) return;
  const { api, el, fmtDuration, listOf, confirmAction, scheduleJobsRefresh } = S.lib;
  const $ = (id) => document.getElementById(id);
  const P = S.planning = { packed: null, estimates: new Map(), calPlan: null, sheetUrl: null, packUrl: null };
  const RANK = { viewer: 0, operator: 1, admin: 2 };
  const MODELS = /\.(stl|obj|ply|3mf|off|glb)$/i;
  // the coupon's features (helixhost/calibration/jobs.py coupon_features): name, nominal mm, what to measure
  const COUPON = [
    ['plate_x', 60, 'plate length'], ['plate_y', 40, 'plate width'], ['plate_z', 4, 'plate thickness'],
    ['hole_4', 4, 'smallest hole Ø'], ['hole_6', 6, 'middle hole Ø'], ['hole_10', 10, 'largest hole Ø'],
    ['pin_3', 3, 'thinnest pin Ø'], ['pin_5', 5, 'middle pin Ø'], ['pin_8', 8, 'thickest pin Ø'],
    ['pin_z', 10, 'pin height'], ['step_1', 6, 'step 1 height'], ['step_2', 8, 'step 2 height'],
    ['step_3', 10, 'step 3 height'], ['step_4', 12, 'step 4 height'],
  ];

  function status(id, msg, kind) {
    const p = $(id);
    p.textContent = msg || '';
    p.hidden = !msg;
    p.classList.toggle('bad', kind === 'bad');
    p.classList.toggle('ok', kind === 'ok');
  }
  const rank = () => RANK[S.role] ?? -1;
  function refusal(e, what) {
    if (e.status === 403) return `${what}: refused (403): ${e.message}`;    // the daemon names the role needed
    return `${what}: ${e.message}`;
  }
  function setBlobImg(img, blob, slot) {
    if (P[slot]) URL.revokeObjectURL(P[slot]);
    P[slot] = URL.createObjectURL(blob);
    img.src = P[slot];
  }

  // --------------------------------------------------------------- roles
  function applyRole() {
    const r = rank();
    $('pack-form').querySelectorAll('button, input, select').forEach((b) => { b.disabled = r < 1 && b.id !== 'btn-pack-files'; });
    $('btn-pack').hidden = r < 1;
    $('btn-cal-make').hidden = r < 1;
    $('readings-form').hidden = r < 2;
    $('readings-admin-only').hidden = r >= 2 || S.role == null;
    if (r >= 1) $('btn-readings-write').disabled = !(P.calPlan && P.calPlan.changes.length);
  }
  document.addEventListener('helix:role', () => { applyRole(); refreshPackFiles(); });
  document.addEventListener('helix:logout', () => {
    P.packed = null; P.calPlan = null; P.estimates.clear(); P.packTask = null; $('pack-progress').hidden = true;
    $('pack-result').hidden = true; $('btn-pack-queue').hidden = true; $('cal-sheet-box').hidden = true;
    $('readings-diff').hidden = true; $('pack-files').replaceChildren();
    ['pack-status', 'cal-status', 'readings-status'].forEach((id) => status(id, ''));
  });

  // ------------------------------------------------------- build planning
  async function refreshPackFiles() {
    let files;
    try { files = listOf(await api('GET', '/api/files'), 'files'); } catch (e) { status('pack-status', e.message, 'bad'); return; }
    const keep = new Map([...$('pack-files').querySelectorAll('li')].map((li) =>
      [li.dataset.file, [li.querySelector('input[type=checkbox]').checked, li.querySelector('input[type=number]').value]]));
    const names = files.map((f) => f.name).filter((n) => MODELS.test(n));
    names.push('builtin:propeller');
    $('pack-files').replaceChildren(...names.map((n) => {
      const [on, copies] = keep.get(n) || [false, '1'];
      return el('li', { 'data-file': n },
        el('label', {}, el('input', { type: 'checkbox', checked: on, 'aria-label': 'pack ' + n }), el('span', { text: n })),
        el('label', { class: 'small muted' }, '×', el('input', { type: 'number', min: 1, max: 1000, step: 1, value: copies,
          'aria-label': 'copies of ' + n })));
    }));
    applyRole();
  }
  $('btn-pack-files').addEventListener('click', refreshPackFiles);

  function packBody() {
    const parts = [];
    for (const li of $('pack-files').querySelectorAll('li')) {
      if (!li.querySelector('input[type=checkbox]').checked) continue;
      const c = Number(li.querySelector('input[type=number]').value);
      if (!Number.isInteger(c) || c < 1 || c > 1000) throw new Error(`copies of ${li.dataset.file} must be a whole number 1..1000`);
      parts.push({ file: li.dataset.file, copies: c });
    }
    if (!parts.length) throw new Error('tick at least one part to pack (upload models in the Jobs card first)');
    const gap = Number($('pack-gap').value);
    if (!isFinite(gap) || gap < 0 || gap > 100) throw new Error('the gap must be 0..100 mm');
    const name = $('pack-name').value.trim() || 'packed';
    if (!/^[A-Za-z0-9_.-]+$/.test(name)) throw new Error('the name may hold letters, digits, "_", "." and "-" only');
    return { parts, gap_mm: gap, rotate: $('pack-rotate').value, name };
  }

  $('pack-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    let body;
    try { body = packBody(); } catch (e) { status('pack-status', e.message, 'bad'); return; }
    const n = body.parts.reduce((a, p) => a + p.copies, 0);
    $('btn-pack').disabled = true; $('btn-pack-queue').hidden = true; $('pack-result').hidden = true; P.packed = null;
    status('pack-status', `Packing ${n} parts (gap ${body.gap_mm} mm, rotate ${body.rotate})…`);
    showProgress({ done: 0, total: n, progress: 0 });
    try {
      // a background task (helixhost/host/pack_tasks.py): progress after each part, and it can be cancelled
      let t = (await api('POST', '/api/jobs/pack', { json: Object.assign({ background: true }, body) })).task;
      P.packTask = t.id;
      $('btn-pack-cancel').hidden = false; $('btn-pack-cancel').disabled = false;
      while (t.state === 'running' || t.state === 'cancelling') {
        showProgress(t);
        status('pack-status', t.done ? `Packing: ${t.done} of ${t.total} parts placed (${t.label})…` : `Packing ${t.total} parts…`);
        await new Promise((res) => setTimeout(res, 300));
        if (P.packTask !== t.id) return;                          // logged out meanwhile
        t = (await api('GET', `/api/jobs/pack/${encodeURIComponent(t.id)}`)).task;
      }
      showProgress(t);
      if (t.state === 'done') showPacked(t.result);
      else if (t.state === 'cancelled') status('pack-status', `Packing cancelled after ${t.done} of ${t.total} parts; nothing was stored.`);
      else status('pack-status', `Packing failed: ${t.error ? t.error.message : t.message}`, 'bad');
    } catch (e) {
      status('pack-status', refusal(e, 'Packing failed'), 'bad');
    } finally {
      P.packTask = null;
      $('btn-pack-cancel').hidden = true;
      $('btn-pack').disabled = false;
    }
  });

  function showProgress(t) {
    const f = Math.max(0, Math.min(1, t.progress || 0));
    $('pack-progress').hidden = false;
    $('pack-progress').dataset.progress = String(f);
    $('pack-progress').dataset.state = t.state || 'running';
    if (t.id) $('pack-progress').dataset.task = t.id;
    $('pack-progress-bar').style.width = (100 * f).toFixed(1) + '%';
    $('pack-progress-text').textContent = `${t.done || 0} / ${t.total || 0} parts`;
  }

  function showPacked(r) {
    P.packed = r;
    const bin = atob(r.picture_png_base64), bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    setBlobImg($('pack-picture'), new Blob([bytes], { type: 'image/png' }), 'packUrl');
    const s = r.summary || {};
    const rows = [['job file', r.file], ['parts', String(s.parts)], ['height', `${s.height_mm} mm`],
      ['lower bound', `${s.volume_lower_bound_mm} mm (volume)`], ['density', `${(100 * s.density).toFixed(1)} %`],
      ['part volume', `${(s.part_volume_mm3 / 1000).toFixed(1)} cm³`], ['gap', `${s.gap_mm} mm`],
      ['rotate', s.rotate], ['packing time', `${s.seconds} s`]];
    $('pack-summary').replaceChildren(...rows.flatMap(([k, v]) => [el('dt', { text: k }), el('dd', { text: v })]));
    $('pack-result').hidden = false;
    $('btn-pack-queue').hidden = false;
    status('pack-status', `Packed ${s.parts} parts into ${r.file}, ${s.height_mm} mm high. Queue it to print.`, 'ok');
  }

  $('btn-pack-cancel').addEventListener('click', async () => {
    if (!P.packTask) return;
    $('btn-pack-cancel').disabled = true;
    try {
      await api('DELETE', `/api/jobs/pack/${encodeURIComponent(P.packTask)}`);
      status('pack-status', 'Cancelling the packing…');
    } catch (e) {
      status('pack-status', refusal(e, 'Could not cancel the packing'), 'bad');
      $('btn-pack-cancel').disabled = false;
    }
  });

  $('btn-pack-queue').addEventListener('click', async () => {
    if (!P.packed) return;
    try {
      const r = await api('POST', '/api/jobs', { json: { file: P.packed.file, name: P.packed.file.replace(/\.ya?ml$/, '') } });
      status('pack-status', `Queued job #${r.job.id} (${P.packed.file}). Check its estimate on the job card, then start it.`, 'ok');
      $('btn-pack-queue').hidden = true;
      scheduleJobsRefresh();
    } catch (e) { status('pack-status', refusal(e, 'Could not queue the packed job'), 'bad'); }
  });

  // ----------------------------------------------------- estimate on a job card
  function estimateText(d) {
    const bits = [`time ${fmtDuration(d.time_s)}`, `${d.revolutions[1] - d.revolutions[0]} revolutions`,
      d.binder_ml === null || d.binder_ml === undefined ? 'binder —' : `binder ${d.binder_ml.toFixed(3)} ml`,
      `sand ${d.sand_total_l.toFixed(2)} l (${d.sand_bound_l.toFixed(3)} l in parts, ${d.sand_loose_l.toFixed(2)} l loose)`];
    if (d.parts && d.parts.length > 1) bits.push(`${d.parts.length} parts`);
    return 'Estimate: ' + bits.join(' · ') + (d.warnings && d.warnings.length ? ' · warning: ' + d.warnings.join('; ') : '');
  }
  function showEstimate(li, id) {
    let box = li.querySelector('.estimate');
    const e = P.estimates.get(id);
    if (!e) return;
    if (!box) { box = el('div', { class: 'estimate', 'data-estimate': id }); li.append(box); }
    box.classList.toggle('bad', !!e.error);
    box.textContent = e.busy ? 'Estimating (slicing every revolution)…' : e.error ? e.error : estimateText(e.data);
    if (e.data) box.dataset.binderMl = String(e.data.binder_ml);
  }
  async function estimate(id, li) {
    P.estimates.set(id, { busy: true });
    showEstimate(li, id);
    try {
      const r = await api('GET', `/api/jobs/${encodeURIComponent(id)}/estimate`);
      P.estimates.set(id, { data: r.estimate });
    } catch (e) {
      P.estimates.set(id, { error: refusal(e, 'No estimate') });
    }
    const now = document.querySelector(`#job-list li[data-job-id="${id}"]`);   // the list may have been rebuilt
    if (now) showEstimate(now, id);
  }
  document.addEventListener('helix:jobs', () => {
    for (const li of $('job-list').children) {
      const id = li.dataset.jobId;
      if (!['queued', 'interrupted', 'failed'].includes(li.dataset.state)) continue;
      const acts = li.querySelector('.jactions');
      if (acts && !acts.querySelector('[data-action=estimate]')) {
        acts.prepend(el('button', { class: 'btn btn-small', type: 'button', 'data-action': 'estimate', text: 'Estimate',
          title: 'time, binder and sand before starting (slices every revolution)', onclick: () => estimate(id, li) }));
      }
      showEstimate(li, id);
    }
  });

  // ----------------------------------------------------------- calibration
  $('cal-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const kind = $('cal-kind').value;
    $('btn-cal-make').disabled = true;
    status('cal-status', `Making the ${kind} job…`);
    try {
      const r = await api('POST', `/api/calibration/${encodeURIComponent(kind)}`);
      $('cal-sheet').textContent = r.sheet || '';
      $('cal-sheet-box').hidden = false;
      $('cal-sheet-box').dataset.kind = kind;
      status('cal-status', r.message || `job ${r.job.id} queued`, 'ok');
      scheduleJobsRefresh();
      setBlobImg($('cal-sheet-img'), await api('GET', `/api/calibration/${encodeURIComponent(kind)}/sheet.png`, { blob: true }), 'sheetUrl');
    } catch (e) {
      status('cal-status', refusal(e, `Could not make the ${kind} job`), 'bad');
    } finally {
      $('btn-cal-make').disabled = false;
    }
  });

  function field(label, id, hint, placeholder) {
    return el('div', { class: 'field' }, el('label', { for: id, text: label }),
      el('input', { id, type: 'text', placeholder: placeholder || '', spellcheck: 'false' }),
      hint ? el('span', { class: 'hint small muted', text: hint }) : null);
  }
  function renderReadingFields() {
    const kind = $('cal-kind').value, box = $('readings-fields');
    P.calPlan = null; $('btn-readings-write').disabled = true; $('readings-diff').hidden = true; status('readings-status', '');
    if (kind === 'nozzle-check') {
      box.replaceChildren(field('Missing nozzles', 'rd-missing', 'nozzle numbers seen missing, e.g. 17, 40-42', '17, 40-42'),
        field('Restored nozzles', 'rd-restored', 'nozzles marked out before that print again', ''));
    } else if (kind === 'head-align') {
      box.replaceChildren(field('Seams', 'rd-seams', 'one "seam angle-index radius-index" per seam, separated by ";", ' +
        'e.g. 1 -2 1; 2 0 0 (the best-aligned vernier index)', '1 -2 1'));
    } else if (kind === 'density-ladder') {
      box.replaceChildren(field('Step', 'rd-step', 'the ladder step that holds (the sheet numbers them), or give the fill', '5'),
        field('or fill', 'rd-fill', 'binder fill 0..1', ''));
    } else {
      box.replaceChildren(el('div', { class: 'small muted', text: 'Caliper values in mm (leave blank what you did not measure):' }),
        el('div', { class: 'fields-grid' }, ...COUPON.map(([k, nom, what]) => el('label', { for: 'rd-' + k },
          `${k} (${what})`, el('input', { id: 'rd-' + k, type: 'number', step: '0.01', min: 0, placeholder: String(nom) })))));
    }
  }
  $('cal-kind').addEventListener('change', renderReadingFields);

  function ints(text, what) {
    const out = [];
    for (const tok of String(text).split(/[\s,]+/).filter(Boolean)) {
      const m = /^(\d+)(?:-(\d+))?$/.exec(tok);
      if (!m) throw new Error(`${what}: "${tok}" is not a nozzle number or range (17 or 40-42)`);
      const a = Number(m[1]), b = m[2] === undefined ? a : Number(m[2]);
      if (b < a || b - a > 10000) throw new Error(`${what}: the range "${tok}" runs backwards or is too long`);
      for (let i = a; i <= b; i++) out.push(i);
    }
    return out;
  }
  function readings(kind) {
    const v = (id) => ($(id) ? $(id).value.trim() : '');
    if (kind === 'nozzle-check') {
      const rd = { missing: ints(v('rd-missing'), 'missing nozzles'), restored: ints(v('rd-restored'), 'restored nozzles') };
      if (!rd.missing.length && !rd.restored.length) throw new Error('give the missing (or restored) nozzle numbers');
      return rd;
    }
    if (kind === 'head-align') {
      const seams = v('rd-seams').split(';').map((s) => s.trim()).filter(Boolean).map((s) => {
        const n = s.split(/[\s,]+/).map(Number);
        if (n.length !== 3 || !n.every(Number.isInteger)) throw new Error(`seam "${s}": give three whole numbers: seam, angle index, radius index`);
        return n;
      });
      if (!seams.length) throw new Error('give at least one seam: "seam angle-index radius-index"');
      return { seams };
    }
    if (kind === 'density-ladder') {
      if (v('rd-step') && v('rd-fill')) throw new Error('give the step or the fill, not both');
      if (v('rd-step')) { const s = Number(v('rd-step')); if (!Number.isInteger(s)) throw new Error('the step is a whole number'); return { step: s }; }
      if (v('rd-fill')) { const f = Number(v('rd-fill')); if (!isFinite(f)) throw new Error('the fill is a number 0..1'); return { fill: f }; }
      throw new Error('give the step that holds (or the fill)');
    }
    const rd = {};
    for (const [k] of COUPON) {
      const t = v('rd-' + k);
      if (!t) continue;
      const x = Number(t);
      if (!isFinite(x) || x <= 0) throw new Error(`${k}: "${t}" is not a length in mm`);
      rd[k] = x;
    }
    if (!Object.keys(rd).length) throw new Error('enter the caliper values you measured (mm)');
    return rd;
  }

  function showPlan(r) {
    const pre = $('readings-diff');
    const lines = (r.diff || '').split('\n').map((l) => el('span', {
      class: l.startsWith('+') && !l.startsWith('+++') ? 'add' : l.startsWith('-') && !l.startsWith('---') ? 'del' : '',
      text: l + '\n' }));
    const extra = [];
    for (const c of r.changes) {
      extra.push(`${Array.isArray(c.key) ? c.key.join('.') : c.key}: ${JSON.stringify(c.old)} -> ${JSON.stringify(c.new)}\n`);
    }
    if (!r.changes.length) extra.push('no value changes\n');
    for (const n of r.notes || []) extra.push(`note: ${n}\n`);        // the coupon's fit and its quality, per axis
    $('readings-diff').dataset.fit = r.fit ? JSON.stringify(r.fit) : '';
    pre.replaceChildren(...extra.map((t) => el('span', { text: t })), ...(r.diff ? [el('span', { text: '\n' }), ...lines] : []));
    pre.hidden = false;
  }

  async function applyReadings(write) {
    const kind = $('cal-kind').value;
    let rd;
    try { rd = write ? P.calPlan.readings : readings(kind); } catch (e) { status('readings-status', e.message, 'bad'); return; }
    $('btn-readings-check').disabled = true; $('btn-readings-write').disabled = true;
    try {
      const r = await api('POST', `/api/calibration/apply/${encodeURIComponent(kind)}`, { json: { readings: rd, write } });
      showPlan(r);
      P.calPlan = write ? null : { kind, readings: rd, changes: r.changes };
      status('readings-status', r.message, write && r.written ? 'ok' : '');
      $('readings-status').dataset.written = r.written ? '1' : '0';
    } catch (e) {
      P.calPlan = null;
      $('readings-diff').hidden = true;
      status('readings-status', e.status === 403 ? `Refused (403): writing the machine profile needs an admin key. ${e.message}`
        : refusal(e, 'The readings were not accepted'), 'bad');
    } finally {
      $('btn-readings-check').disabled = false;
      $('btn-readings-write').disabled = !(P.calPlan && P.calPlan.changes.length);
    }
  }
  $('readings-form').addEventListener('submit', (ev) => { ev.preventDefault(); applyReadings(false); });
  $('btn-readings-write').addEventListener('click', async () => {
    if (!P.calPlan || P.calPlan.kind !== $('cal-kind').value) return;
    const ok = await confirmAction('Write the machine profile?',
      `${P.calPlan.changes.length} value(s) change as the diff shows; the old values go to the dated history beside the ` +
      'profile. A job printing now keeps the old profile: the change applies after the daemon restarts.', 'Write profile');
    if (ok) applyReadings(true);
  });

  renderReadingFields();
  if (S.role) { applyRole(); refreshPackFiles(); }
})();
