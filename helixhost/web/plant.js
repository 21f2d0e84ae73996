/* helixhost dashboard: the build box and the plant's network (issue 24).
 *
 * Loaded after app.js; uses its helpers (window.helixDashboard.lib) and its helix:role event.
 * Routes: GET|POST /api/printer/build_box {"action": "open"|"emptied"|"exchanged", "note"}, GET /api/notify.
 */
(() => {
  'use strict';
  const S = window.helixDashboard;
  if (!S || !S.lib) return;
  const { api, confirmAction } = S.lib;
  const $ = (id) => document.getElementById(id);
  const RANK = { viewer: 0, operator: 1, admin: 2 };
  const when = (t) => (t ? new Date(t * 1000).toLocaleString() : '–');
  const ago = (t) => (t ? `${Math.max(0, Math.round(Date.now() / 1000 - t))} s ago` : 'never');

  function say(msg, bad) {
    const p = $('box-status');
    p.textContent = msg || '';
    p.hidden = !msg;
    p.classList.toggle('bad', !!bad);
  }

  async function refreshBox() {
    if (!S.key) return;
    let b;
    try { b = await api('GET', '/api/printer/build_box'); } catch (e) { return; }
    const st = $('box-state');
    st.textContent = b.state === 'full' ? 'FULL' : b.state === 'open' ? 'OPEN' : 'empty, ready';
    st.className = `pill ${b.state === 'empty' ? 'pill-on' : 'pill-off'}`;
    let detail = '';
    if (b.state === 'full' && b.job) detail = `Job ${b.job.id} (${b.job.name}) printed into it, finished ${when(b.job.finished)}. The next job waits until the box is emptied or exchanged.`;
    else if (b.state === 'open') detail = 'The drive is switched off. Confirm the box once it is empty or exchanged.';
    else detail = 'The next job may start.';
    if (b.last) detail += ` Last confirmed ${b.last.action} by ${b.last.who || 'unknown'}, ${when(b.last.time)}${b.last.note ? `: ${b.last.note}` : ''}.`;
    if (!b.interlock) detail += ' (interlock off in the settings)';
    $('box-detail').textContent = detail;
    const op = (RANK[S.role] ?? -1) >= 1;
    $('btn-box-open').hidden = !op || b.state === 'open';
    $('btn-box-emptied').hidden = !op || b.state === 'empty';
    $('btn-box-exchanged').hidden = !op || b.state === 'empty';
  }

  async function refreshNotify() {
    if (!S.key) return;
    let n;
    try { n = await api('GET', '/api/notify'); } catch (e) { return; }
    const tb = $('notify-targets');
    tb.replaceChildren();
    for (const t of n.targets || []) {
      const tr = document.createElement('tr');
      const ok = !t.error && (t.connected !== false);
      for (const v of [t.target, ok ? 'ok' : 'failing', String(t.backlog), ago(t.last_ok), t.error || t.broker_error || '']) {
        const td = document.createElement('td');
        td.textContent = v;
        tr.append(td);
      }
      tr.children[1].className = ok ? 'ok' : 'bad';
      tb.append(tr);
    }
    $('notify-none').hidden = (n.targets || []).length > 0;
    const o = n.opcua || {};
    $('opcua-line').textContent = o.enabled ? `OPC UA: ${o.running ? 'serving' : 'not running'} at ${o.endpoint || ''}${o.error ? ` (${o.error})` : ''}` : 'OPC UA: off (opcua.enabled in the settings)';
  }

  async function act(action) {
    const text = { open: 'The drive is switched off (no torque) before anyone reaches in. Open the build box?',
      emptied: 'Confirm the build box is empty and closed: the next job may then start.',
      exchanged: 'Confirm a fresh build box is in place: the next job may then start.' }[action];
    if (!(await confirmAction(`Build box: ${action}`, text, action === 'open' ? 'Open it' : 'Confirm'))) return;
    const note = action === 'open' ? undefined : ($('box-note').value || undefined);
    try {
      await api('POST', '/api/printer/build_box', { json: { action, note } });
      say(`build box ${action}`, false);
      $('box-note').value = '';
    } catch (e) {
      say(`build box ${action}: ${e.message}`, true);
    }
    refreshBox();
  }

  $('btn-box-open').addEventListener('click', () => act('open'));
  $('btn-box-emptied').addEventListener('click', () => act('emptied'));
  $('btn-box-exchanged').addEventListener('click', () => act('exchanged'));
  document.addEventListener('helix:role', () => { refreshBox(); refreshNotify(); });
  setInterval(() => { if (!document.hidden) { refreshBox(); refreshNotify(); } }, 3000);
})();
