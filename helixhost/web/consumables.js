/* helixhost dashboard: consumables and service (issue 23): materials on hand, heads (health 0-10, nozzles
 * out, a heat strip of drops per nozzle), the service plan (due / OVERDUE, Done), warnings for the shift.
 *
 * Loaded after app.js; builds its own card (#card-consumables) after the machine state card and uses
 * window.helixDashboard.lib (api, el).  Events: helix:role (refresh, show the operator's buttons),
 * helix:jobs (refresh: a job ended or started), helix:logout.  Polls GET /api/consumables every 10 s.
 * Routes: GET /api/consumables, POST /api/materials/{kind}/load, POST /api/maintenance/{name}/done.
 */
(() => {
  'use strict';
  const S = window.helixDashboard;
  if (!S || !S.lib) return;
  const { api, el } = S.lib;
  const RANK = { viewer: 0, operator: 1, admin: 2 };
  const C = S.consumables = { data: null, timer: null };

  const css = `
#card-consumables .cons-warn { margin: 0 0 .75rem; padding: .4rem .6rem; border-left: 3px solid var(--bad);
  background: #2a1517; list-style: none; }
#card-consumables .cons-warn li { margin: .15rem 0; }
#card-consumables table { width: 100%; border-collapse: collapse; }
#card-consumables td, #card-consumables th { padding: .2rem .3rem; text-align: left; vertical-align: middle; }
#card-consumables .meter { height: .55rem; background: var(--line); border-radius: 4px; overflow: hidden; min-width: 5rem; }
#card-consumables .meter > span { display: block; height: 100%; background: var(--ok); }
#card-consumables .meter.low > span { background: var(--warn); }
#card-consumables .meter.over > span, #card-consumables .meter.empty > span { background: var(--bad); }
#card-consumables .score { font-weight: 700; padding: .05rem .45rem; border-radius: 6px; }
#card-consumables .s-good { background: #14532d; color: #bbf7d0; }
#card-consumables .s-mid { background: #713f12; color: #fde68a; }
#card-consumables .s-bad { background: #7f1d1d; color: #fecaca; }
#card-consumables canvas.strip { width: 100%; height: 18px; display: block; border-radius: 3px; }
#card-consumables .state-overdue { color: var(--bad); font-weight: 700; }
#card-consumables .state-due { color: var(--warn); font-weight: 600; }
#card-consumables h3 { font-size: .9rem; margin: .8rem 0 .3rem; }
#card-consumables form.cons-load { display: flex; gap: .4rem; flex-wrap: wrap; margin-top: .4rem; }
#card-consumables form.cons-load input { width: 7rem; }`;
  document.head.append(el('style', { text: css }));

  const card = el('section', { class: 'card', id: 'card-consumables' },
    el('h2', {}, 'Consumables & service ', el('span', { class: 'muted small', id: 'cons-machine' })),
    el('ul', { class: 'cons-warn small', id: 'cons-warnings', hidden: true }),
    el('h3', {}, 'Materials'), el('table', { class: 'small', id: 'cons-materials' }),
    el('form', { class: 'cons-load small', id: 'cons-load-form', hidden: true },
      el('select', { id: 'cons-load-kind' }, ...['binder', 'sand', 'activator'].map((k) => el('option', { value: k, text: k }))),
      el('input', { id: 'cons-load-amount', type: 'number', min: '0', step: 'any', placeholder: 'amount', required: true }),
      el('input', { id: 'cons-load-lot', type: 'text', placeholder: 'lot' }),
      el('button', { class: 'btn btn-small', type: 'submit', id: 'btn-cons-load' }, 'Load')),
    el('p', { class: 'small status-line', id: 'cons-status', hidden: true }),
    el('h3', {}, 'Heads ', el('span', { class: 'muted small' }, '(health 0-10 from the last nozzle check; strip: drops per nozzle, red = out)')),
    el('div', { id: 'cons-heads' }),
    el('h3', {}, 'Service plan'), el('table', { class: 'small', id: 'cons-plan' }));
  const anchor = document.getElementById('card-state');
  if (anchor && anchor.parentNode) anchor.after(card); else (document.getElementById('app') || document.body).append(card);
  const $ = (id) => document.getElementById(id);
  const canAct = () => (RANK[S.role] ?? -1) >= 1;

  function say(msg, bad) {
    const p = $('cons-status');
    p.textContent = msg || ''; p.hidden = !msg;
    p.classList.toggle('bad', !!bad); p.classList.toggle('ok', !bad && !!msg);
  }
  const f2 = (x) => (Math.abs(x) >= 100 ? x.toFixed(0) : x.toFixed(2));
  const big = (x) => (x >= 1e9 ? (x / 1e9).toFixed(2) + ' G' : x >= 1e6 ? (x / 1e6).toFixed(2) + ' M' : x >= 1e3 ? (x / 1e3).toFixed(1) + ' k' : x >= 10 || x === 0 ? String(Math.round(x)) : x.toPrecision(2));

  function meter(frac, cls) {
    const m = el('div', { class: 'meter ' + (cls || '') }, el('span'));
    m.firstChild.style.width = Math.max(0, Math.min(100, 100 * frac)).toFixed(1) + '%';
    return m;
  }

  function drawStrip(canvas, h) {
    const bins = h.strip || [], n = bins.length || 1;
    const w = canvas.width = 256, ht = canvas.height = 18;
    const g = canvas.getContext('2d');
    const max = Math.max(1, ...bins);
    g.fillStyle = '#0b0e12'; g.fillRect(0, 0, w, ht);
    bins.forEach((v, i) => {          // cold (blue) .. hot (amber) by drops
      const t = v / max;
      g.fillStyle = `rgb(${Math.round(40 + 205 * t)},${Math.round(60 + 98 * t)},${Math.round(200 - 190 * t)})`;
      g.fillRect(Math.floor(i * w / n), 0, Math.ceil(w / n), ht);
    });
    g.fillStyle = '#ef4444';
    (h.out_nozzles || []).forEach((j) => g.fillRect(Math.floor(j * w / h.nozzles), 0, 2, ht));
  }

  function render(d) {
    C.data = d;
    $('cons-machine').textContent = '(' + d.machine + ')';
    const w = $('cons-warnings');
    w.replaceChildren(...d.warnings.map((x) => el('li', { text: x })));
    w.hidden = !d.warnings.length;
    $('cons-materials').replaceChildren(...d.materials.map((m) => {
      if (!m.loaded_ever) return el('tr', { 'data-kind': m.kind }, el('td', { text: m.kind }), el('td', { class: 'muted', colspan: 3, text: 'not loaded (not tracked)' }));
      const cls = m.empty ? 'empty' : m.low ? 'low' : '';
      return el('tr', { 'data-kind': m.kind, class: cls },
        el('td', { text: m.kind }), el('td', {}, meter(m.loaded > 0 ? m.on_hand / m.loaded : 0, cls)),
        el('td', { text: `${f2(m.on_hand)} ${m.unit}${m.low ? ' LOW' : ''}` }), el('td', { class: 'muted', text: 'lot ' + (m.lot || '-') }));
    }));
    $('cons-heads').replaceChildren(...d.heads.map((h) => {
      const sc = h.score >= 8 ? 's-good' : h.score >= 5 ? 's-mid' : 's-bad';
      const trend = h.trend < 0 ? ` ▼${-h.trend}` : h.trend > 0 ? ` ▲${h.trend}` : '';
      const c = el('canvas', { class: 'strip', 'aria-label': `drops per nozzle of head ${h.head}` });
      drawStrip(c, h);
      return el('div', { class: 'cons-head', 'data-head': h.head },
        el('div', { class: 'small' }, `Head ${h.head} `, el('span', { class: 'score ' + sc, text: `${h.score}/10` }),
          ` ${h.out} of ${h.nozzles} nozzles out${trend} · ${big(h.drops)} drops`),
        c);
    }));
    $('cons-plan').replaceChildren(...d.maintenance.map((p) => {
      const cls = p.fraction >= 1 ? 'over' : p.fraction >= 0.9 ? 'low' : '';
      const worst = p.limits.reduce((a, b) => (b.fraction > a.fraction ? b : a));
      const btn = canAct() ? el('button', { class: 'btn btn-small', type: 'button', onclick: () => done(p.item) }, 'Done') : null;
      return el('tr', { 'data-item': p.item },
        el('td', { text: p.item + (p.head != null ? ` (head ${p.head})` : '') }), el('td', {}, meter(p.fraction, cls)),
        el('td', { class: 'state-' + p.state, text: (p.state === 'overdue' ? 'OVERDUE' : p.state) + (p.blocking ? ' · blocks starts' : '') }),
        el('td', { class: 'muted', text: `${big(worst.used)} / ${big(worst.every)} ${worst.by}` }), el('td', {}, btn));
    }));
    $('cons-load-form').hidden = !canAct();
  }

  async function refresh() {
    if (!S.key && !S.role) return;
    try { render(await api('GET', '/api/consumables')); } catch (e) { say('consumables: ' + e.message, true); }
  }

  async function done(item) {
    try {
      const r = await api('POST', `/api/maintenance/${encodeURIComponent(item)}/done`, { json: {} });
      say(r.message); refresh();
    } catch (e) { say(`${item}: ${e.message}`, true); }
  }

  $('cons-load-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const kind = $('cons-load-kind').value;
    try {
      const r = await api('POST', `/api/materials/${kind}/load`, { json: { amount: Number($('cons-load-amount').value), lot: $('cons-load-lot').value } });
      say(r.message); refresh();
    } catch (e) { say(`load ${kind}: ${e.message}`, true); }
  });

  document.addEventListener('helix:role', () => { refresh(); clearInterval(C.timer); C.timer = setInterval(refresh, 10000); });
  document.addEventListener('helix:jobs', () => refresh());
  document.addEventListener('helix:logout', () => { clearInterval(C.timer); C.data = null; say(''); });
})();
