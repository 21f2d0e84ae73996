/* helixhost dashboard: the build record and the parts' serials (issue 22).
 *
 * Loaded after app.js; uses its state (window.helixDashboard) and helpers (lib.api, lib.el, lib.showError).
 * - Every job that has started gets a "Record" button in the job list: GET /api/jobs/{id}/record.pdf writes
 *   record.json + record.pdf on the daemon (data_dir/records/job_<id>/, their sha256 in the audit trail) and
 *   the PDF is downloaded.
 * - The current job's parts (the parts panel and the part named under the pointer on the live disk) show
 *   each part's serial: GET /api/jobs/{id}/parts, once per job.
 */
(() => {
  'use strict';
  const S = window.helixDashboard;
  if (!S || !S.lib) return;
  const { api, el, showError, clearError } = S.lib;
  const serials = new Map();          // job id -> {part index: serial} (or null while loading / failed)

  async function recordPdf(id, btn) {
    btn.disabled = true;
    const old = btn.textContent;
    btn.textContent = 'Record…';
    try {
      const blob = await api('GET', `/api/jobs/${encodeURIComponent(id)}/record.pdf`, { blob: true });
      const u = URL.createObjectURL(blob);
      const a = el('a', { href: u, download: `record-job${id}.pdf` });
      document.body.append(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(u), 60000);
      clearError();
    } catch (e) {
      showError(`Could not make the build record of job #${id}: ${e.message}`);
    } finally {
      btn.disabled = false;
      btn.textContent = old;
    }
  }

  document.addEventListener('helix:jobs', (ev) => {
    const jobs = Array.isArray(ev.detail) ? ev.detail : [];
    const byId = new Map(jobs.map((j) => [String(j.id), j]));
    for (const li of document.querySelectorAll('#job-list li.job')) {
      const j = byId.get(li.dataset.jobId);
      const actions = li.querySelector('.jactions');
      if (!j || !actions || actions.querySelector('[data-action=record]')) continue;
      if (String(j.state) === 'queued') continue;       // nothing printed yet
      const b = el('button', { class: 'btn btn-small', type: 'button', 'data-action': 'record', text: 'Record',
        title: 'the build record (PDF; record.json beside it on the daemon)' });
      b.addEventListener('click', () => recordPdf(j.id, b));
      actions.append(b);
    }
  });

  async function loadSerials(id) {
    if (serials.has(id)) return serials.get(id);
    serials.set(id, null);
    try {
      const ans = await api('GET', `/api/jobs/${encodeURIComponent(id)}/parts`);
      const m = {};
      for (const p of ans.parts || []) m[p.part] = p.serial;
      serials.set(id, m);
      annotate();
      return m;
    } catch (e) {
      setTimeout(() => serials.delete(id), 10000);    // try again later
      return null;
    }
  }

  function current() {
    const st = S.status;
    return st && st.job_id !== null && st.job_id !== undefined ? String(st.job_id) : null;
  }

  function annotate() {
    const id = current();
    if (id === null) return;
    const m = serials.get(id);
    if (m === undefined) { loadSerials(id); return; }
    if (!m) return;
    const list = document.getElementById('parts-list');
    if (list) {
      [...list.children].forEach((li) => {
        const span = li.querySelector('span');
        const idx = span ? parseInt(span.textContent, 10) : NaN;
        if (!span || !m[idx] || li.querySelector('.serial')) return;
        span.after(el('span', { class: 'serial small muted', text: ` ${m[idx]} ` }));
      });
    }
    const hint = document.getElementById('disk-hint');
    if (hint && !hint.hidden && !hint.dataset.serial) {
      const t = hint.textContent || '';
      const mt = /part (\d+)/i.exec(t);
      if (mt && m[mt[1]] && !t.includes(m[mt[1]])) {
        hint.dataset.serial = '1';
        hint.textContent = `${t} · serial ${m[mt[1]]}`;
        hint.dataset.serial = '';
      }
    }
  }

  const obs = new MutationObserver(() => annotate());
  for (const id of ['parts-list', 'disk-hint']) {
    const n = document.getElementById(id);
    if (n) obs.observe(n, { childList: true, characterData: true, subtree: true });
  }
  document.addEventListener('helix:logout', () => serials.clear());
})();
