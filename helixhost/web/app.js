/* helixhost operator dashboard.
 *
 * Plain JS, no build step, no third-party code: the controller PC may be offline.
 * Talks only to the daemon that served this page (docs/CONTRACTS.md, "Daemon"):
 *   HTTP  /api/...           with header X-Api-Key
 *   WS    /websocket?token=    status events (>= 2 Hz), job events, log lines; the token is one-shot
 *                              (POST /api/access/oneshot right before connecting): no key in any URL
 * Light by design: live pictures are fetched at most once a second and only while a print is active
 * and the tab is visible, one request in flight at a time; the log keeps the last LOG_MAX lines; the job list
 * is only rebuilt when its content changed.
 */
(() => {
  'use strict';

  const LOG_MAX = 300;                 // lines kept in the log tail (older ones are dropped from the DOM)
  const LIVE_ACTIVE_MS = 1000;         // live picture refresh while printing (server rate-limits too)
  const LIVE_IDLE_MS = 15000;          // ... and while idle
  const JOBS_POLL_MS = 15000;          // safety net besides job events
  const STATUS_STALE_MS = 5000;        // no status for this long on an open socket -> warn
  const WS_BACKOFF_MIN_MS = 500;
  const WS_BACKOFF_MAX_MS = 10000;
  const KEY_STORE = 'helixhost.api_key';
  const DISK_SPAN = 1.02;              // disk.png covers radius DISK_SPAN * r_max
  const TERMINAL = new Set(['completed', 'aborted', 'failed', 'cancelled']);
  const IDLE_STATES = new Set(['idle', 'ready', 'disconnected', 'offline', 'completed', 'aborted', 'failed', 'unavailable',
    'estop', 'emergency_stop', 'error', 'fault', 'stopped', 'unknown', '']);
  const RESETTABLE = new Set(['estop', 'error', 'fault', 'emergency_stop']);
  const BAD_STATES = new Set(['error', 'fault', 'failed', 'estop', 'emergency_stop', 'unavailable']);

  const $ = (id) => document.getElementById(id);
  const S = {
    key: null,
    status: null,             // latest status dict
    statusAt: 0,              // performance.now() of it
    prevAng: null,            // {a, t}: arm angle (deg) of the previous full status and when it came
    rate: 0,                  // arm turns per wall second used to turn the arm between status samples
    machine: {},              // lines_per_rev, r_min_mm, r_max_mm, phi0_deg, name (where the daemon says)
    uploadLimitBytes: null,
    ws: null, wsAttempt: 0, wsTimer: null, wsWanted: false, wsOpen: false,
    liveTimer: null, liveBusy: false, liveFast: false, disk: null, strip: null, liveRev: null,
    jobsSig: '', jobsTimer: null, jobsRefreshTimer: null, previews: new Map(),
    historySig: '',
    bannerMsg: '', bannerDismissed: '',
    rafId: 0,
    armDeg: null,
  };
  window.helixDashboard = S;   // for debugging in the browser console

  // ---------------------------------------------------------------- helpers
  class ApiError extends Error {
    constructor(status, code, message) { super(message); this.status = status; this.code = code; }
  }

  const num = (v) => (typeof v === 'number' && isFinite(v)) ? v : null;
  const fmt = (v, digits, unit) => { const n = num(v); return n === null ? '—' : n.toFixed(digits) + (unit || ''); };

  function fmtDuration(s) {
    s = num(s);
    if (s === null || s < 0) return '—';
    s = Math.round(s);
    const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), sec = s % 60;
    if (h) return `${h} h ${String(m).padStart(2, '0')} min`;
    if (m) return `${m} min ${String(sec).padStart(2, '0')} s`;
    return `${sec} s`;
  }

  function fmtBytes(b) {
    b = num(b);
    if (b === null) return '—';
    const u = ['B', 'KiB', 'MiB', 'GiB', 'TiB'];
    let i = 0;
    while (b >= 1024 && i < u.length - 1) { b /= 1024; i++; }
    return (i ? b.toFixed(1) : String(b)) + ' ' + u[i];
  }

  function fmtTime(v) {
    if (v === null || v === undefined || v === '') return '—';
    let d;
    if (typeof v === 'number') d = new Date(v > 1e12 ? v : v * 1000);
    else d = new Date(v);
    if (isNaN(d.getTime())) return String(v);
    return d.toLocaleString();
  }

  function el(tag, attrs, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === 'class') e.className = v;
      else if (k === 'text') e.textContent = v;
      else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
      else e.setAttribute(k, v === true ? '' : v);
    }
    for (const c of children) if (c !== null && c !== undefined) e.append(c);
    return e;
  }

  function setText(id, text) { const e = $(id); if (e && e.textContent !== text) e.textContent = text; }
  function text(id) { const e = $(id); return e ? e.textContent : ''; }

  function refusalMessage(status) {
    return `The daemon refused this API key (${status}). Find the key in <data_dir>/api_key or the server.api_key setting.`;
  }

  function unreachableMessage() {
    return `Cannot reach the daemon at ${location.host}. Check that "helixhost serve" is running on the controller PC ` +
      'and that this computer can reach it, then reload the page.';
  }

  async function errorFromResponse(r) {
    let code = 'http_' + r.status, message = '';
    try {
      const text = await r.text();
      try {
        const j = JSON.parse(text);
        if (j && j.error) {
          if (typeof j.error === 'string') message = j.error;
          else { code = j.error.code || code; message = j.error.message || ''; }
        } else if (j && j.message) message = j.message;
      } catch (_) { message = text.trim().slice(0, 300); }
    } catch (_) { /* no body */ }
    if (r.status === 403 && code === 'role_required') { /* keep the daemon's message: it names the role */ }
    else if (r.status === 401 || r.status === 403) message = refusalMessage(r.status);
    else if (r.status === 413 && !/limit/i.test(message)) {
      message = `The file is larger than the daemon's upload limit${S.uploadLimitBytes ? ' (' + fmtBytes(S.uploadLimitBytes) + ')' : ''}. ` +
        'Use a smaller file (e.g. a decimated mesh) or raise server.upload_limit_mb in the settings.' + (message ? ' (' + message + ')' : '');
    }
    if (!message) message = `The daemon answered ${r.status} ${r.statusText || ''}`.trim() + '.';
    return new ApiError(r.status, code, message);
  }

  async function api(method, path, opts = {}) {
    const headers = { 'X-Api-Key': S.key || '' };
    let body = opts.body;
    if (opts.json !== undefined) { headers['Content-Type'] = 'application/json'; body = JSON.stringify(opts.json); }
    let r;
    try {
      r = await fetch(path, { method, headers, body, cache: 'no-store' });
    } catch (e) {
      throw new ApiError(0, 'unreachable', unreachableMessage());
    }
    if (!r.ok) {
      const err = await errorFromResponse(r);
      if ((r.status === 401 || (r.status === 403 && err.code !== 'role_required')) && !opts.noAuthLogout) authLost(err.message);
      throw err;
    }
    if (opts.blob) return r.blob();
    const ct = r.headers.get('Content-Type') || '';
    if (ct.includes('json')) return r.json();
    return r.text();
  }

  // -------------------------------------------------------------- banners
  function showError(msg) {
    if (!msg) return;
    S.bannerMsg = msg;
    setText('error-text', msg);
    $('error-banner').hidden = false;
  }
  function clearError(msg) {
    if (msg === undefined || S.bannerMsg === msg) { $('error-banner').hidden = true; S.bannerMsg = ''; }
  }
  $('error-close').addEventListener('click', () => { S.bannerDismissed = S.bannerMsg; clearError(); });

  function setWsBanner(text) {
    const b = $('ws-banner');
    if (!text) { b.hidden = true; return; }
    setText('ws-banner', text);
    b.hidden = false;
  }

  function confirmAction(title, text, okLabel) {
    const d = $('confirm-dialog');
    setText('confirm-title', title);
    setText('confirm-text', text);
    setText('confirm-ok', okLabel || 'Confirm');
    return new Promise((resolve) => {
      const done = () => { d.removeEventListener('close', done); resolve(d.returnValue === 'ok'); };
      d.returnValue = 'cancel';
      d.addEventListener('close', done);
      d.showModal();
      $('confirm-cancel').focus();
    });
  }

  // ---------------------------------------------------------------- login
  function showLogin(message) {
    $('app').hidden = true;
    $('login').hidden = false;
    $('btn-logout').hidden = true;
    $('btn-estop').hidden = true;
    const le = $('login-error');
    if (message) { le.textContent = message; le.hidden = false; } else le.hidden = true;
    $('api-key').focus();
  }

  function authLost(message) {
    if (!S.key) return;
    stopSession();
    sessionStorage.removeItem(KEY_STORE);
    showLogin(message);
  }

  async function tryLogin(key, fromStorage) {
    S.key = key;
    let st;
    try {
      st = await api('GET', '/api/printer', { noAuthLogout: true });
    } catch (e) {
      S.key = null;
      if (e.status === 401 || e.status === 403) sessionStorage.removeItem(KEY_STORE);
      let msg = e.message;
      if (e.status === 404) msg = `${location.host} answered 404 for /api/printer: this page is not being served by ` +
        '"helixhost serve" (or by a different version of it). Open the address the daemon prints when it starts.';
      showLogin(msg);
      return false;
    }
    sessionStorage.setItem(KEY_STORE, key);
    startSession(st);
    loadRole();
    return true;
  }

  $('login-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const key = $('api-key').value.trim();
    if (!key) { showLogin('Enter the API key first.'); return; }
    $('btn-login').disabled = true;
    try { await tryLogin(key, false); } finally { $('btn-login').disabled = false; }
  });

  $('btn-logout').addEventListener('click', () => {
    sessionStorage.removeItem(KEY_STORE);
    stopSession();
    $('api-key').value = '';
    showLogin('');
  });

  function startSession(printer) {
    $('login').hidden = true;
    $('login-error').hidden = true;
    $('app').hidden = false;
    $('btn-logout').hidden = false;
    $('btn-estop').hidden = false;
    setText('log-max', String(LOG_MAX));
    absorbInfo(printer);
    const st = (printer && printer.status) ? printer.status : printer;
    if (st && typeof st === 'object') onStatus(st);
    refreshJobs(); refreshHistory(); refreshLogs(); refreshFilesInfo();
    S.wsWanted = true;
    connectWs();
    scheduleLive(0);
    S.jobsTimer = setInterval(() => { if (!document.hidden) { refreshJobs(); if (S.role === 'admin') refreshAudit(); } }, JOBS_POLL_MS);
    S.staleTimer = setInterval(checkStale, 1000);
    if (!S.rafId) S.rafId = requestAnimationFrame(frame);
  }

  function stopSession() {
    S.wsWanted = false;
    if (S.ws) { try { S.ws.close(1000, 'logout'); } catch (_) { /* already closed */ } S.ws = null; }
    clearTimeout(S.wsTimer); clearTimeout(S.liveTimer); clearInterval(S.jobsTimer); clearTimeout(S.jobsRefreshTimer);
    clearInterval(S.staleTimer);
    setWsBanner('');
    setConn(false, 'offline');
    for (const u of S.previews.values()) if (u) URL.revokeObjectURL(u);
    S.previews.clear();
    S.jobsSig = ''; S.historySig = '';
    $('job-list').replaceChildren();
    $('log').replaceChildren();
    S.key = null;
    S.role = null;
    $('whoami').hidden = true; $('card-audit').hidden = true; $('upload-form').hidden = false;
    document.dispatchEvent(new CustomEvent('helix:logout'));
  }

  // Pick up machine facts and limits wherever the daemon puts them (version, printer, files answers).
  function absorbInfo(obj) {
    if (!obj || typeof obj !== 'object') return;
    const m = obj.machine && typeof obj.machine === 'object' ? obj.machine : null;
    const src = [obj, m, obj.status && typeof obj.status === 'object' ? obj.status : null].filter(Boolean);
    for (const o of src) {
      for (const k of ['lines_per_rev', 'r_min_mm', 'r_max_mm', 'phi0_deg', 'layer_mm']) {
        if (num(o[k]) !== null) S.machine[k] = o[k];
      }
      if (typeof o.machine === 'string') S.machine.name = o.machine;
      if (typeof o.name === 'string' && o === m) S.machine.name = o.name;
      if (typeof o.profile === 'string') S.machine.name = o.profile;
      let lim = null;
      if (num(o.upload_limit_bytes) !== null) lim = o.upload_limit_bytes;
      else if (num(o.max_upload_bytes) !== null) lim = o.max_upload_bytes;
      else if (num(o.upload_limit_mb) !== null) lim = o.upload_limit_mb * 1024 * 1024;
      else if (o.limits && num(o.limits.upload_bytes) !== null) lim = o.limits.upload_bytes;
      else if (o.limits && num(o.limits.upload_limit_mb) !== null) lim = o.limits.upload_limit_mb * 1024 * 1024;
      if (lim !== null) S.uploadLimitBytes = lim;
    }
    if (S.machine.name) setText('machine-name', S.machine.name);
    if (S.uploadLimitBytes) setText('upload-limit', 'max ' + fmtBytes(S.uploadLimitBytes));
  }

  async function refreshFilesInfo() {
    try { absorbInfo(await api('GET', '/api/files')); } catch (e) { /* not essential */ }
  }

  // --------------------------------------------------------------- status
  function setConn(on, text) {
    const c = $('conn');
    c.className = 'pill ' + (on ? 'pill-on' : 'pill-off');
    setText('conn', text);
  }

  function isActive(st) {
    return !!st && !IDLE_STATES.has(String(st.state || '').toLowerCase());
  }

  function onStatus(st, partial) {
    // partial: a merged progress/state event; it carries no fresh arm angle, so the timing is left alone.
    const now = performance.now();
    absorbInfo(st);
    if (!partial) {
      const ang = num(st.angle_deg);
      if (ang !== null && S.prevAng && now - S.prevAng.t > 50) {
        const dt = (now - S.prevAng.t) / 1000;
        const dturn = ((((ang - S.prevAng.a) / 360) % 1) + 1) % 1;    // forward motion since the last sample
        const measured = dt < 2 ? dturn / dt : 0;
        const v = Math.abs(num(st.speed_rps) || 0);
        // The drive's speed is the truth at time scale 1; a simulator running faster than real time shows
        // up as samples moving faster than the reported speed, and then the samples win.
        S.rate = v > 0 ? (measured > 1.5 * v ? measured : v) : 0;
      }
      if (ang !== null) S.prevAng = { a: ang, t: now };
      S.statusAt = now;
    }
    S.status = st;
    renderStatus(st);
  }

  function renderStatus(st) {
    const state = String(st.state || 'unknown');
    const sl = state.toLowerCase();
    setText('state', state);
    const pill = $('state-pill');
    pill.className = 'pill st-' + sl.replace(/[^a-z_]/g, '_');
    setText('state-pill', state);
    document.body.dataset.state = sl;

    const rev = num(st.revolution), tot = num(st.revolutions_total);
    // the daemon counts revolutions of the job from 0; operators count layers from 1 (as OctoPrint does)
    const shownRev = rev === null ? null : (st.job_id !== null && st.job_id !== undefined && tot ? Math.min(tot, rev + 1) : rev);
    setText('revolution', rev === null ? '—' : (tot ? `${shownRev} / ${tot}` : String(shownRev)));
    setText('z', fmt(st.z_mm, 3, ' mm'));
    setText('angle', fmt(st.angle_deg, 1, '°'));
    setText('speed', num(st.speed_rps) === null ? '—' : `${st.speed_rps.toFixed(3)} rev/s`);
    const lag = st.loop_lag_ms;
    if (lag && typeof lag === 'object') setText('lag', num(lag.p99) === null ? '—' : `${lag.p99.toFixed(1)} ms p99`);
    else setText('lag', fmt(lag, 1, ' ms'));
    setText('time-left', isActive(st) || num(st.time_left_s) ? fmtDuration(st.time_left_s) : '—');
    const jn = st.job_name || (st.job && st.job.name) || '';
    setText('cur-job', st.job_id === null || st.job_id === undefined ? '—' : (jn ? `#${st.job_id} ${jn}` : `#${st.job_id}`));

    const p = num(st.progress);
    const pct = p === null ? 0 : Math.max(0, Math.min(1, p)) * 100;
    $('progress-bar').style.width = pct.toFixed(1) + '%';
    setText('progress-text', p === null ? '—' : pct.toFixed(1) + ' %');
    $('progress-bar').parentElement.dataset.progress = p === null ? '' : String(p);

    // driver buffer gauge
    const f = num(st.buffer_fill);
    const arc = $('gauge-arc');
    const fp = f === null ? 0 : Math.max(0, Math.min(1, f)) * 100;
    arc.setAttribute('stroke-dasharray', `${fp.toFixed(1)} 100`);
    arc.style.opacity = fp > 0.5 ? '1' : '0';   // a round cap alone would draw a dot at 0 %
    arc.classList.toggle('low', f !== null && f < 0.2 && isActive(st));
    arc.classList.toggle('mid', f !== null && f >= 0.2 && f < 0.5 && isActive(st));
    setText('gauge-text', f === null ? '—' : Math.round(fp) + ' %');
    $('buffer-gauge').dataset.fill = f === null ? '' : String(f);
    setText('buffer-lines', num(st.buffer_lines) === null ? '' : `(${st.buffer_lines} lines)`);

    // link health
    const link = st.link || {};
    const ls = $('link-state');
    const linkOk = link.connected !== false;
    ls.className = 'v ' + (link.connected === undefined ? '' : (linkOk ? 'link-ok' : 'link-bad'));
    setText('link-state', link.connected === undefined ? '—' : (linkOk ? 'connected' : 'DISCONNECTED'));
    setText('link-retx', num(link.retransmits) === null ? '—' : String(link.retransmits));
    setText('link-crc', num(link.crc_errors) === null ? '—' : String(link.crc_errors));
    setText('link-tx', fmtBytes(link.bytes_tx));
    setText('link-rx', fmtBytes(link.bytes_rx));

    const drive = st.drive || {};
    let dtext = drive.state ? String(drive.state) : '—';
    if (drive.connected === false) dtext = 'DISCONNECTED';
    if (drive.fault) dtext += drive.fault === true ? ' · FAULT' : ' · fault ' + drive.fault;
    setText('drive', dtext);

    const msg = st.message ? String(st.message) : '';
    $('status-message').hidden = !msg;
    setText('status-message', msg);
    // self-healing: a job paused by a link loss resumes by itself (status.auto_resume, helixhost/host/printing/heal.py)
    const ar = st.auto_resume || {};
    let arText = '';
    if (ar.pending) arText = `Automatic resume: ${ar.link_healthy ? `in ${fmt(ar.resume_in_s, 1, ' s')}` : 'waiting for the link'}` +
      ` (${num(ar.used) === null ? 0 : ar.used} of ${ar.max} used for this job)`;
    else if (num(ar.used) && st.job_id !== null && st.job_id !== undefined) arText = `Automatic resumes of this job: ${ar.used} of ${ar.max}` + (ar.message ? ` — ${ar.message}` : '');
    $('auto-resume').hidden = !arText;
    setText('auto-resume', arText);

    // errors go to the banner, in the daemon's words (which say what to do)
    let problem = '';
    const engine = st.engine || {};
    if (engine.available === false || sl === 'unavailable') {
      problem = 'The print engine is not available' + (engine.error ? `: ${engine.error}` : '.') +
        ' Check that the inkjet driver and the servo drive are powered and connected, and the inkjet/drive urls in the settings; then restart the daemon.';
    } else if (BAD_STATES.has(sl)) problem = msg || `The printer is in state "${state}". Check the log below, fix the cause, then start the job again.`;
    else if (drive.fault) problem = `The drive reports a fault${drive.fault === true ? '' : ': ' + drive.fault}. ` +
      (msg || 'Check the drive\'s display and the log; clear the fault on the drive, then resume or restart the job.');
    else if (isActive(st) && link.connected === false) problem = 'The inkjet driver link is down: check the cable to the driver board. ' + msg;
    if (problem && problem !== S.bannerDismissed) showError(problem);
    else if (!problem && S.bannerMsg && S.bannerMsg.startsWith('The drive reports')) clearError();

    // live pictures: switch to the fast refresh as soon as a print becomes active
    const act = isActive(st);
    if (act && !S.liveFast && S.key && !S.liveBusy) scheduleLive(0);
    S.liveFast = act;

    // controls
    const hasJob = st.job_id !== null && st.job_id !== undefined;
    $('btn-pause').disabled = !(hasJob && sl === 'printing');
    $('btn-resume').disabled = !(hasJob && sl === 'paused');
    $('btn-abort').disabled = !(hasJob && isActive(st));
    $('btn-reset').hidden = !RESETTABLE.has(sl);
    renderParts(st);
    highlightCurrentJob();
  }

  // issue 13: the current job's parts, each with an Exclude button (POST /api/jobs/{id}/exclude)
  function renderParts(st) {
    const parts = Array.isArray(st.parts) ? st.parts : [];
    const panel = $('parts-panel');
    if (!panel) return;
    panel.hidden = !(parts.length > 1 && isActive(st));
    const key = JSON.stringify([st.job_id, parts, st.state]);
    if (panel.dataset.key === key) return;
    panel.dataset.key = key;
    const list = $('parts-list');
    list.replaceChildren(...parts.map((p) => el('li', {},
      el('span', { text: `${p.index}. ${p.label}` + (p.excluded_from !== null && p.excluded_from !== undefined
        ? ` — excluded from line ${p.excluded_from}` : '') }),
      (p.excluded_from === null || p.excluded_from === undefined)
        ? el('button', { class: 'btn btn-small', type: 'button', text: 'Exclude',
          onclick: () => excludePart(st.job_id, p) })
        : null)));
  }

  async function excludePart(id, p) {
    const ok = await confirmAction(`Exclude part ${p.index}?`,
      `${p.label} stops printing from the next revolution not yet sent to the driver; the other parts go on. ` +
      'This cannot be undone.', 'Exclude part');
    if (!ok) return;
    try {
      await api('POST', `/api/jobs/${encodeURIComponent(id)}/exclude`, { json: { part: p.index } });
      clearError();
    } catch (e) {
      showError(`Could not exclude part ${p.index} of job #${id}: ${e.message}`);
    }
  }

  function checkStale() {
    // An open socket that stopped carrying status means a stuck or overloaded daemon: say so.
    if (!S.wsOpen || !S.statusAt) return;
    const age = performance.now() - S.statusAt;
    if (age > STATUS_STALE_MS) {
      setWsBanner(`No status from the daemon for ${Math.round(age / 1000)} s: the values shown are not live. ` +
        'The controller PC may be overloaded; check its log (below) and its CPU load.');
      S.staleShown = true;
    } else if (S.staleShown) {
      setWsBanner('');
      S.staleShown = false;
    }
  }

  // ------------------------------------------------------------ roles and audit (issue 15)
  async function loadRole() {
    let me;
    try { me = await api('GET', '/api/access/whoami'); } catch (_) { return; }
    S.role = me.role;
    document.body.dataset.role = me.role || '';
    setText('whoami', `${me.name} · ${me.role}`);
    $('whoami').hidden = false;
    $('card-audit').hidden = me.role !== 'admin';
    if (me.role === 'viewer') $('upload-form').hidden = true;     // the daemon refuses it anyway (403 names the role)
    if (me.role === 'admin') refreshAudit();
    document.dispatchEvent(new CustomEvent('helix:role', { detail: me }));   // planning.js (issues 13, 14)
  }

  async function refreshAudit() {
    let rows;
    try { rows = listOf(await api('GET', '/api/audit?limit=50'), 'audit'); } catch (_) { return; }
    $('audit').tBodies[0].replaceChildren(...rows.map((a) => el('tr', { title: a.detail || '' },
      el('td', { text: fmtTime(a.time) }),
      el('td', { text: a.who ? `${a.who} (${a.role})` : '(wrong key)' }),
      el('td', { text: a.remote || '' }),
      el('td', { text: `${a.method} ${a.path}` }),
      el('td', { class: a.status >= 400 ? 'r-failed' : '', text: String(a.status) }))));
  }
  $('btn-audit-refresh').addEventListener('click', refreshAudit);

  // ------------------------------------------------------------ websocket
  async function connectWs() {
    if (!S.wsWanted || !S.key) return;
    const proto = location.protocol === 'https:' ? 'wss' : 'ws';
    let token;
    try {
      token = (await api('POST', '/api/access/oneshot')).token;   // one connection, 10 s; never the key in a URL
    } catch (e) {
      if (S.wsWanted && e.status !== 401 && e.status !== 403) scheduleReconnect();
      return;
    }
    if (!S.wsWanted || !S.key) return;
    const url = `${proto}://${location.host}/websocket?token=${encodeURIComponent(token)}`;
    let ws;
    try { ws = new WebSocket(url); } catch (e) { scheduleReconnect(); return; }
    S.ws = ws;
    ws.onopen = () => {
      if (S.ws !== ws) return;
      S.wsOpen = true; S.wsAttempt = 0;
      setConn(true, 'live');
      setWsBanner('');
      refreshJobs(); refreshHistory();
    };
    ws.onmessage = (ev) => {
      if (S.ws !== ws) return;
      let msg;
      try { msg = JSON.parse(ev.data); } catch (_) { return; }
      if (Array.isArray(msg)) msg.forEach(onEvent); else onEvent(msg);
    };
    ws.onclose = () => {
      if (S.ws !== ws) return;
      S.ws = null; S.wsOpen = false;
      if (S.wsWanted) scheduleReconnect();
    };
    ws.onerror = () => { /* onclose follows */ };
  }

  function scheduleReconnect() {
    setConn(false, 'disconnected');
    const delay = Math.min(WS_BACKOFF_MAX_MS, WS_BACKOFF_MIN_MS * 2 ** S.wsAttempt) + Math.random() * 250;
    S.wsAttempt++;
    setWsBanner(`Disconnected from the daemon: the machine state shown is not live. Reconnecting in ` +
      `${Math.ceil(delay / 1000)} s (attempt ${S.wsAttempt})… If this persists, check that "helixhost serve" is running.`);
    clearTimeout(S.wsTimer);
    S.wsTimer = setTimeout(async () => {
      if (!S.wsWanted) return;
      // Poll once over HTTP: refreshes the state while the socket is down and finds out a revoked key.
      try {
        const st = await api('GET', '/api/printer');
        absorbInfo(st);
        onStatus(st && st.status ? st.status : st);
      } catch (e) {
        if (!S.wsWanted) return;
        if (e.status === 0) { scheduleReconnect(); return; }
      }
      connectWs();
    }, delay);
  }

  function onEvent(msg) {
    if (!msg || typeof msg !== 'object') return;
    const type = String(msg.type || msg.event || '');
    if (type === 'hello') { absorbInfo(msg); return; }
    if (type === 'status') {
      const st = msg.status || msg.data || msg;
      onStatus(st);
      return;
    }
    if (type === 'log' || type === 'logs') {
      if (Array.isArray(msg.lines)) msg.lines.forEach((l) => appendLog(l));
      else appendLog({ time: msg.time, level: msg.level, logger: msg.logger, line: msg.line !== undefined ? msg.line : (msg.message || msg.text || '') });
      return;
    }
    if (type === 'progress') {
      // between status messages: merge the moving fields into the last status
      if (S.status) {
        const st = Object.assign({}, S.status);
        for (const k of ['progress', 'buffer_fill']) if (msg[k] !== undefined) st[k] = msg[k];
        onStatus(st, true);
      }
      return;
    }
    if (type === 'state') {
      if (S.status) onStatus(Object.assign({}, S.status, { state: msg.state, message: msg.message || '' }), true);
      scheduleJobsRefresh();
      return;
    }
    if (type === 'fault' || type === 'error' || type === 'alarm') {
      const src = msg.source ? `${msg.source}: ` : '';
      showError(`Fault (${src}${msg.message || (msg.error && msg.error.message) || 'see the log'}). ` +
        'The print stops; fix the cause shown here and in the log, then start the job again.');
      return;
    }
    if (type === 'job' || type === 'report' || type.startsWith('job_')) {
      const state = String(msg.state || (msg.job && msg.job.state) || '').toLowerCase();
      if (state === 'failed' || state === 'interrupted') {
        showError(`Job #${msg.job_id !== undefined && msg.job_id !== null ? msg.job_id : '?'} ${state}: ` +
          (msg.message || (msg.job && msg.job.message) || 'see the log for the reason.'));
      }
      scheduleJobsRefresh();
    }
    // link / drive / speed events arrive as log lines too; nothing else to do here
  }

  // ------------------------------------------------------------------ log
  function appendLog(line, level) {
    if (line === undefined || line === null) return;
    if (typeof line === 'object') {
      const o = line;
      level = level || o.level || o.levelname;
      const body = o.line !== undefined ? String(o.line) : (o.message || o.msg || JSON.stringify(o));
      if (/\b(DEBUG|INFO|WARNING|ERROR|CRITICAL)\b/.test(body)) line = body;   // already a formatted log line
      else {
        let ts = '';
        if (num(o.time) !== null) ts = new Date(o.time * 1000).toLocaleTimeString();
        line = [ts, o.level || '', o.logger ? o.logger + ':' : '', body].filter(Boolean).join(' ');
      }
    }
    const text = String(line);
    const log = $('log');
    const lvl = level || (text.match(/\b(DEBUG|INFO|WARNING|ERROR|CRITICAL)\b/) || [])[1] || '';
    log.append(el('span', { class: lvl ? 'lvl-' + lvl : null, text: text.replace(/\n+$/, '') + '\n' }));
    while (log.childNodes.length > LOG_MAX) log.removeChild(log.firstChild);
    if ($('log-follow').checked) log.scrollTop = log.scrollHeight;
  }

  async function refreshLogs() {
    try {
      const r = await api('GET', `/api/logs?lines=${LOG_MAX}`);
      let lines = [];
      if (Array.isArray(r)) lines = r;
      else if (r && Array.isArray(r.lines)) lines = r.lines;
      else if (r && Array.isArray(r.logs)) lines = r.logs;
      else if (typeof r === 'string') lines = r.split('\n').filter(Boolean);
      $('log').replaceChildren();
      lines.slice(-LOG_MAX).forEach((l) => appendLog(l));
    } catch (e) {
      if (e.status !== 401 && e.status !== 403) appendLog(`(could not read the log: ${e.message})`, 'WARNING');
    }
  }

  // ----------------------------------------------------------------- jobs
  function scheduleJobsRefresh() {
    clearTimeout(S.jobsRefreshTimer);
    S.jobsRefreshTimer = setTimeout(() => { refreshJobs(); refreshHistory(); }, 250);
  }

  function listOf(r, key) {
    if (Array.isArray(r)) return r;
    if (r && Array.isArray(r[key])) return r[key];
    if (r && Array.isArray(r.items)) return r.items;
    return [];
  }

  async function refreshJobs() {
    let jobs;
    try { jobs = listOf(await api('GET', '/api/jobs'), 'jobs'); } catch (e) {
      if (e.status !== 401 && e.status !== 403) showError('Could not read the job list: ' + e.message);
      return;
    }
    const order = { printing: 0, paused: 1, interrupted: 2, queued: 3, failed: 4 };
    const shown = jobs.filter((j) => !['completed', 'aborted'].includes(String(j.state)))
      .sort((a, b) => ((order[a.state] ?? 9) - (order[b.state] ?? 9)) || (Number(a.id) - Number(b.id)))
      .slice(0, 100);
    const sig = JSON.stringify(shown.map((j) => [j.id, j.state, j.name, j.message, j.progress]));
    if (sig === S.jobsSig) return;
    S.jobsSig = sig;
    renderJobs(shown);
    // forget previews of jobs that went away
    const ids = new Set(jobs.map((j) => String(j.id)));
    for (const [id, u] of S.previews) if (!ids.has(id)) { if (u) URL.revokeObjectURL(u); S.previews.delete(id); }
  }

  function jobName(j) {
    return j.name || j.file || (j.file_name) || `job ${j.id}`;
  }

  function renderJobs(jobs) {
    const list = $('job-list');
    const busy = isActive(S.status);
    const items = jobs.map((j) => {
      const state = String(j.state || '');
      const img = el('img', { alt: 'preview of ' + jobName(j), class: 'preview', 'data-job': j.id,
        title: 'preview: click to enlarge', onclick: (ev) => ev.currentTarget.classList.toggle('big') });
      loadPreview(j.id, img);
      const actions = el('div', { class: 'jactions' });
      if (state === 'queued' || state === 'interrupted' || state === 'failed') {
        actions.append(el('button', {
          class: 'btn btn-primary btn-small', type: 'button', 'data-action': 'start', disabled: busy,
          text: state === 'queued' ? 'Start' : 'Start again', onclick: () => jobAction(j.id, 'start'),
        }));
      }
      if (state === 'printing' || state === 'paused') {
        actions.append(el('span', { class: 'small muted', text: state === 'printing' ? 'printing…' : 'paused' }));
      } else {
        actions.append(el('button', {
          class: 'btn btn-small', type: 'button', 'data-action': 'delete', text: 'Remove',
          onclick: async () => {
            if (await confirmAction('Remove this job?', `“${jobName(j)}” is removed from the queue.`, 'Remove')) {
              try { await api('DELETE', `/api/jobs/${encodeURIComponent(j.id)}`); } catch (e) { showError(e.message); }
              refreshJobs();
            }
          },
        }));
      }
      const meta = [state];
      if (j.file && j.file !== j.name) meta.push(j.file);
      if (num(j.revolutions) !== null) meta.push(`${j.revolutions} revolutions`);
      if (j.created_at || j.created) meta.push(fmtTime(j.created_at || j.created));
      return el('li', { class: 'job', 'data-job-id': j.id, 'data-state': state },
        img,
        el('div', { class: 'info' },
          el('div', { class: 'jname', text: `#${j.id} ${jobName(j)}` }),
          el('div', { class: 'jmeta', text: meta.join(' · ') }),
          j.message ? el('div', { class: 'jmeta jmsg', title: String(j.message), text: String(j.message) }) : null),
        actions);
    });
    list.replaceChildren(...items);
    $('job-empty').hidden = items.length > 0;
    highlightCurrentJob();
    document.dispatchEvent(new CustomEvent('helix:jobs', { detail: jobs }));  // planning.js adds the estimates
  }

  function highlightCurrentJob() {
    const cur = S.status && S.status.job_id !== undefined && S.status.job_id !== null ? String(S.status.job_id) : null;
    const busy = isActive(S.status);
    for (const li of $('job-list').children) {
      li.classList.toggle('current', li.dataset.jobId === cur);
      const b = li.querySelector('[data-action=start]');
      if (b) b.disabled = busy;
    }
  }

  async function loadPreview(id, img) {
    const key = String(id);
    if (S.previews.has(key)) {
      const u = S.previews.get(key);
      if (u) img.src = u; else img.replaceWith(el('div', { class: 'noimg' }));
      return;
    }
    S.previews.set(key, null);
    try {
      const blob = await api('GET', `/api/jobs/${encodeURIComponent(id)}/preview.png`, { blob: true });
      const u = URL.createObjectURL(blob);
      S.previews.set(key, u);
      img.src = u;
    } catch (e) {
      S.previews.delete(key);   // try again on the next rebuild (the preview may still be rendering)
      img.alt = 'no preview yet';
    }
  }

  async function jobAction(id, action) {
    if (action === 'abort') {
      const ok = await confirmAction('Abort the print?',
        'The arm stops quickly and firing stops. The print cannot be resumed; the part will be incomplete.', 'Abort print');
      if (!ok) return;
    }
    const buttons = ['btn-pause', 'btn-resume', 'btn-abort'].map($);
    buttons.forEach((b) => { b.disabled = true; });
    try {
      const r = await api('POST', `/api/jobs/${encodeURIComponent(id)}/${action}`);
      if (r && typeof r === 'object' && r.state) scheduleJobsRefresh();
      clearError();
    } catch (e) {
      showError(`Could not ${action} job #${id}: ${e.message}`);
    } finally {
      if (S.status) renderStatus(S.status);
      scheduleJobsRefresh();
    }
  }

  $('btn-pause').addEventListener('click', () => S.status && jobAction(S.status.job_id, 'pause'));
  $('btn-resume').addEventListener('click', () => S.status && jobAction(S.status.job_id, 'resume'));
  $('btn-abort').addEventListener('click', () => S.status && jobAction(S.status.job_id, 'abort'));

  $('btn-estop').addEventListener('click', async () => {
    const ok = await confirmAction('EMERGENCY STOP?',
      'The arm stops at once and the inkjet stops firing. The current print cannot be resumed. ' +
      'Check the machine before starting another job.', 'EMERGENCY STOP');
    if (!ok) return;
    try {
      await api('POST', '/api/printer/emergency_stop');
      showError('Emergency stop sent. Check the machine and clear the cause, then press Reset printer (Machine card) before starting a job.');
    } catch (e) {
      showError('The emergency stop request failed: ' + e.message + ' Use the machine\'s hardware stop button NOW.');
    }
  });

  $('btn-reset').addEventListener('click', async () => {
    const ok = await confirmAction('Reset the printer?',
      'This clears a drive fault and makes the printer ready again. Check the machine first: the arm must be free ' +
      'to turn and the cause of the stop fixed.', 'Reset');
    if (!ok) return;
    $('btn-reset').disabled = true;
    try {
      const r = await api('POST', '/api/printer/reset');
      clearError();
      if (r && r.status) onStatus(r.status);
    } catch (e) {
      showError('The reset failed: ' + e.message);
    } finally {
      $('btn-reset').disabled = false;
    }
  });

  // -------------------------------------------------------------- history
  // "aborted by KEY at TIME (how)" from the audit trail (the store's aborted_by/aborted_at); a message that only
  // repeats the state ("completed: ...", "aborted by the operator") is not shown twice
  function resultText(result, h) {
    let msg = String(h.message || '');
    if (msg.toLowerCase().startsWith(result.toLowerCase())) msg = msg.slice(result.length).replace(/^[\s:—-]+/, '');
    if (h.aborted_by) {
      if (/^by the operator\b/.test(msg)) msg = msg.replace(/^by the operator[\s;,:]*/, '');
      const how = h.aborted_how ? ` (${h.aborted_how})` : '';
      const at = new Date(Number(h.aborted_at) * 1000);      // the date is in the Finished column beside it
      const when = isNaN(at.getTime()) ? fmtTime(h.aborted_at) : at.toLocaleTimeString();
      return `${result} by ${h.aborted_by} at ${when}${how}` + (msg ? ' — ' + msg : '');
    }
    return result + (msg ? ' — ' + msg : '');
  }

  async function refreshHistory() {
    let rows;
    try {
      const r = await api('GET', '/api/history');
      rows = listOf(r, 'history');
      if (!rows.length) rows = listOf(r, 'jobs');
    } catch (e) { return; }
    const sig = JSON.stringify(rows.slice(0, 50));
    if (sig === S.historySig) return;
    S.historySig = sig;
    const tb = $('history').tBodies[0];
    tb.replaceChildren(...rows.slice(0, 50).map((h) => {
      const result = String(h.state || h.result || h.kind || '');
      const start = h.started_at || h.started, end = h.finished_at || h.ended_at || h.finished || h.time || h.at;
      let dur = num(h.duration_s);
      if (dur === null && start && end) {
        const a = new Date(typeof start === 'number' ? start * 1000 : start), b = new Date(typeof end === 'number' ? end * 1000 : end);
        if (!isNaN(a) && !isNaN(b)) dur = (b - a) / 1000;
      }
      const name = h.name || h.job_name || h.file || (h.job_id !== undefined ? `job ${h.job_id}` : '');
      return el('tr', { title: h.message || '' },
        el('td', { text: (h.job_id !== undefined ? `#${h.job_id} ` : (h.id !== undefined ? `#${h.id} ` : '')) + name }),
        el('td', { class: 'r-' + result.toLowerCase(), text: resultText(result, h) }),
        el('td', { text: fmtTime(end) }),
        el('td', { text: fmtDuration(dur) }));
    }));
    $('history-empty').hidden = rows.length > 0;
  }

  // --------------------------------------------------------------- upload
  function setUploadStatus(text, bad) {
    const u = $('upload-status');
    u.hidden = !text;
    u.textContent = text || '';
    u.classList.toggle('bad', !!bad);
  }

  function uploadFile(file, units, onProgress) {
    // XMLHttpRequest rather than fetch: it reports upload progress for big meshes.
    return new Promise((resolve, reject) => {
      const xhr = new XMLHttpRequest();
      xhr.open('POST', '/api/files');
      xhr.setRequestHeader('X-Api-Key', S.key);
      xhr.upload.onprogress = (e) => { if (e.lengthComputable) onProgress(e.loaded / e.total); };
      xhr.onerror = () => reject(new ApiError(0, 'unreachable', unreachableMessage()));
      xhr.onload = async () => {
        if (xhr.status >= 200 && xhr.status < 300) {
          try { resolve(JSON.parse(xhr.responseText)); } catch (_) { resolve({}); }
          return;
        }
        const r = new Response(xhr.responseText, { status: xhr.status, statusText: xhr.statusText });
        const err = await errorFromResponse(r);
        if (xhr.status === 401 || xhr.status === 403) authLost(err.message);
        reject(err);
      };
      const fd = new FormData();
      fd.append('file', file, file.name);
      if (units) fd.append('units', units);
      xhr.send(fd);
    });
  }

  $('upload-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const file = $('file-input').files[0];
    if (!file) { setUploadStatus('Choose a model (STL, OBJ, PLY, 3MF) or a job .yaml file first.', true); return; }
    if (S.uploadLimitBytes && file.size > S.uploadLimitBytes) {
      const tooBig = `“${file.name}” is ${fmtBytes(file.size)}, larger than the daemon's upload limit of ` +
        `${fmtBytes(S.uploadLimitBytes)}. Use a smaller file or raise server.upload_limit_mb.`;
      setUploadStatus(tooBig, true);
      showError(tooBig);
      return;
    }
    const btn = $('btn-upload');
    btn.disabled = true;
    try {
      setUploadStatus(`Uploading “${file.name}” (${fmtBytes(file.size)})…`);
      const units = /\.ya?ml$/i.test(file.name) ? '' : $('units').value;
      const up = await uploadFile(file, units, (f) => setUploadStatus(`Uploading “${file.name}”: ${Math.round(f * 100)} %`));
      absorbInfo(up);
      const stored = (up && (up.name || (up.file && (up.file.name || up.file)) || up.filename)) || file.name;
      setUploadStatus(`Uploaded; placing and checking “${stored}”…`);
      const body = { file: typeof stored === 'string' ? stored : file.name, name: file.name.replace(/\.[^.]+$/, '') };
      if (units) body.units = units;
      const r = await api('POST', '/api/jobs', { json: body });
      const job = (r && r.job) ? r.job : r;
      setUploadStatus(`Queued job #${job && job.id !== undefined ? job.id : '?'} “${body.name}”.`);
      $('file-input').value = '';
      S.jobsSig = '';
      refreshJobs();
    } catch (e) {
      setUploadStatus(e.message, true);
      showError(`Upload of “${file.name}” failed: ${e.message}`);
    } finally {
      btn.disabled = false;
    }
  });

  // --------------------------------------------------------- live picture
  function scheduleLive(ms) {
    clearTimeout(S.liveTimer);
    S.liveTimer = setTimeout(refreshLive, ms);
  }

  async function fetchBitmap(kind) {
    const blob = await api('GET', `/api/printer/live/${kind}.png?marker=0`, { blob: true });
    if (window.createImageBitmap) return createImageBitmap(blob);
    return new Promise((res, rej) => {
      const u = URL.createObjectURL(blob);
      const im = new Image();
      im.onload = () => { URL.revokeObjectURL(u); res(im); };
      im.onerror = () => { URL.revokeObjectURL(u); rej(new Error('bad image')); };
      im.src = u;
    });
  }

  async function refreshLive() {
    const active = isActive(S.status);
    if (!S.key) return;
    if (document.hidden || S.liveBusy) { scheduleLive(active ? LIVE_ACTIVE_MS : LIVE_IDLE_MS); return; }
    S.liveBusy = true;
    try {
      const [disk, strip] = await Promise.allSettled([fetchBitmap('disk'), fetchBitmap('strip')]);
      if (disk.status === 'fulfilled') { if (S.disk && S.disk.close) S.disk.close(); S.disk = disk.value; }
      if (strip.status === 'fulfilled') {
        if (S.strip && S.strip.close) S.strip.close();
        S.strip = strip.value;
        const c = $('strip-canvas');
        const h = Math.max(40, Math.min(180, Math.round(c.width * S.strip.height / Math.max(1, S.strip.width))));
        if (c.height !== h) c.height = h;
      }
      S.liveRev = S.status ? S.status.revolution : null;
      $('disk-canvas').dataset.loaded = S.disk ? '1' : '0';
      $('strip-canvas').dataset.loaded = S.strip ? '1' : '0';
    } finally {
      S.liveBusy = false;
      if (S.key) scheduleLive(isActive(S.status) ? LIVE_ACTIVE_MS : LIVE_IDLE_MS);
    }
  }

  function currentArmDeg() {
    const st = S.status;
    if (!st || num(st.angle_deg) === null) return null;
    let deg = st.angle_deg;
    if (String(st.state).toLowerCase() === 'printing' && S.rate > 0) {
      // between status samples, turn the arm at the measured rate (at most 0.75 s past the last sample)
      const dt = Math.min(0.75, (performance.now() - S.statusAt) / 1000);
      deg += S.rate * 360 * dt;
    }
    return ((deg % 360) + 360) % 360;
  }

  function drawDisk(deg) {
    const c = $('disk-canvas');
    const ctx = c.getContext('2d');
    const W = c.width, H = c.height, cx = W / 2, cy = H / 2, R = Math.min(W, H) / 2 - 2;
    ctx.clearRect(0, 0, W, H);
    ctx.save();
    ctx.beginPath(); ctx.arc(cx, cy, R, 0, 2 * Math.PI); ctx.clip();
    ctx.fillStyle = '#0b0d10'; ctx.fillRect(0, 0, W, H);
    if (S.disk) ctx.drawImage(S.disk, cx - R, cy - R, 2 * R, 2 * R);
    ctx.restore();
    if (S.diskOverlay) S.diskOverlay(ctx, { cx, cy, R });   // diskpick.js: the part under the pointer (issue 13)
    // the daemon's disk picture spans +-1.02 r_max (helixhost.printer._render_disk)
    const rmax = num(S.machine.r_max_mm), rmin = num(S.machine.r_min_mm);
    const outer = R / DISK_SPAN;
    const inner = rmax && rmin !== null ? Math.max(0.02, rmin / rmax) * outer : 0.25 * outer;
    ctx.strokeStyle = 'rgba(141,150,163,0.6)'; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.arc(cx, cy, outer, 0, 2 * Math.PI); ctx.stroke();
    ctx.beginPath(); ctx.arc(cx, cy, inner, 0, 2 * Math.PI); ctx.stroke();
    if (deg === null) return;
    // the arm: machine angle counter-clockwise from +x, y up (canvas y points down)
    const a = deg * Math.PI / 180, ca = Math.cos(a), sa = -Math.sin(a);
    ctx.strokeStyle = '#f59e0b'; ctx.lineCap = 'round';
    ctx.lineWidth = 3;
    ctx.beginPath(); ctx.moveTo(cx, cy); ctx.lineTo(cx + outer * ca, cy + outer * sa); ctx.stroke();
    ctx.lineWidth = 9;   // the print heads, from the innermost to the outermost nozzle
    ctx.beginPath(); ctx.moveTo(cx + inner * ca, cy + inner * sa); ctx.lineTo(cx + outer * ca, cy + outer * sa); ctx.stroke();
    ctx.fillStyle = '#f59e0b';
    ctx.beginPath(); ctx.arc(cx, cy, 6, 0, 2 * Math.PI); ctx.fill();
  }

  function drawStrip(frac) {
    const c = $('strip-canvas');
    const ctx = c.getContext('2d');
    const W = c.width, H = c.height;
    ctx.fillStyle = '#0b0d10'; ctx.fillRect(0, 0, W, H);
    if (S.strip) ctx.drawImage(S.strip, 0, 0, W, H);
    if (frac === null) return;
    const x = Math.round(frac * (W - 1)) + 0.5;
    ctx.strokeStyle = '#f59e0b'; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, H); ctx.stroke();
    ctx.fillStyle = '#f59e0b';
    ctx.beginPath(); ctx.moveTo(x - 6, 0); ctx.lineTo(x + 6, 0); ctx.lineTo(x, 8); ctx.fill();
  }

  let lastDraw = 0;
  function frame(t) {
    S.rafId = requestAnimationFrame(frame);
    if (!S.key || t - lastDraw < 33) return;     // ~30 frames/s at most
    const active = isActive(S.status);
    if (!active && t - lastDraw < 500) return;   // idle: 2 frames/s is plenty
    lastDraw = t;
    const deg = currentArmDeg();
    S.armDeg = deg;
    drawDisk(deg);
    const c = $('disk-canvas');
    c.dataset.armDeg = deg === null ? '' : deg.toFixed(2);
    let frac = null;
    const st = S.status;
    const L = num(S.machine.lines_per_rev) || (st && num(st.lines_per_rev));
    if (deg !== null) {
      const phi0 = num(S.machine.phi0_deg) || 0;
      frac = ((((deg - phi0) / 360) % 1) + 1) % 1;
    } else if (st && num(st.line) !== null && L) {
      frac = (st.line % L) / L;
    }
    drawStrip(frac);
    const line = st && num(st.line) !== null ? (L ? `${st.line % L} of ${L}` : String(st.line)) : '—';
    setText('strip-line', line);
    setText('live-rev', st && num(st.revolution) !== null && st.job_id !== null && st.job_id !== undefined
      ? `revolution ${text('revolution')}` : '');
    $('strip-canvas').dataset.frac = frac === null ? '' : frac.toFixed(4);
  }

  document.addEventListener('visibilitychange', () => {
    if (!document.hidden && S.key) { scheduleLive(0); refreshJobs(); }
  });

  // ---------------------------------------------- for planning.js (build planning, calibration: issues 13, 14)
  S.lib = { api, el, num, fmt, fmtDuration, listOf, showError, clearError, confirmAction, refreshJobs,
            scheduleJobsRefresh };
  S.lib.excludePart = excludePart;          // diskpick.js: click a part on the live disk (issue 13)

  // ----------------------------------------------------------------- boot
  async function boot() {
    try {
      const r = await fetch('/api/version', { cache: 'no-store' });
      if (r.ok) {
        const v = await r.json();
        absorbInfo(v);
        const parts = [];
        if (v.server || v.name) parts.push(v.server || v.name);
        if (v.version) parts.push(v.version);
        if (v.api) parts.push('API ' + v.api);
        setText('version', parts.join(' '));
      }
    } catch (_) { /* shown on login if the daemon is unreachable */ }
    const key = sessionStorage.getItem(KEY_STORE);
    if (key) await tryLogin(key, true); else showLogin('');
  }
  boot();
})();
