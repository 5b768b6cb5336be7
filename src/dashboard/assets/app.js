// kfml dashboard: the fleet view (#/) and the stream view (#/stream/<id>), fed by Server-Sent
// Events from `kfml dashboard`. No library, no build step: the plots are drawn on canvases.
'use strict';
(() => {
  const $ = (s) => document.querySelector(s);
  const collator = new Intl.Collator(undefined, { numeric: true });
  let source = null;
  let clockOffset = 0; // Date.now() − the server's wall clock
  let staleS = 5;
  const serverNow = () => Date.now() - clockOffset;

  function fmt(v, digits = 4) {
    if (v === null || v === undefined || !Number.isFinite(v)) return '—';
    const a = Math.abs(v);
    if (a !== 0 && (a >= 1e5 || a < 1e-3)) return v.toExponential(digits - 1);
    return v.toPrecision(digits);
  }
  function el(tag, cls, text) {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  }
  function faultText(fault, fp) {
    if (fault === 'mismatch') return 'mismatch';
    if (fault === 'parameter') return fp.length ? 'fault: ' + fp.join(', ') : 'fault (naming…)';
    return 'none';
  }
  function badge(fault, fp) {
    return el('span', 'badge ' + fault, faultText(fault, fp));
  }
  // A fault that cleared within this many seconds is still shown (as cleared): one raised and
  // cleared between two pushes would otherwise never be seen.
  const RECENT_FAULT_S = 30;
  // The state a row shows: the stream's fault, else `cleared` for a recent one, else `none`.
  function shownFault(r) {
    if (r.fault !== 'none') return r.fault;
    if (r.last_fault && (serverNow() - r.last_fault.w) / 1000 < RECENT_FAULT_S) return 'cleared';
    return 'none';
  }
  function rowBadge(r, shown) {
    if (shown !== 'cleared') return badge(r.fault, r.fp);
    const lf = r.last_fault;
    const what = lf.fault === 'mismatch' ? 'mismatch' : lf.fp.length ? lf.fp.join(', ') : 'fault';
    return el('span', 'badge cleared', `cleared: ${what} at t = ${fmt(lf.t, 5)}`);
  }

  // One push channel at a time: the view's.
  function connect(url, onMessage) {
    if (source) source.close();
    const conn = $('#conn');
    conn.textContent = 'connecting…';
    conn.className = 'conn';
    source = new EventSource(url);
    source.onopen = () => { conn.textContent = 'live'; conn.className = 'conn live'; };
    source.onerror = () => { conn.textContent = 'reconnecting…'; conn.className = 'conn down'; };
    source.onmessage = (ev) => {
      const msg = JSON.parse(ev.data);
      if (typeof msg.now === 'number') clockOffset = Date.now() - msg.now;
      onMessage(msg);
    };
  }

  // ---------------------------------------------------------------- fleet view
  const fleet = { rows: new Map(), trs: new Map(), order: [], pending: false };

  function openFleet() {
    $('#where').textContent = 'fleet';
    connect('/api/fleet/events', (msg) => {
      staleS = msg.stale_s;
      $('#stale-s').textContent = String(staleS);
      if (msg.full) fleet.rows.clear();
      for (const r of msg.rows) fleet.rows.set(r.id, r);
      if (!fleet.pending) {
        fleet.pending = true;
        requestAnimationFrame(renderFleet);
      }
    });
  }

  function matches(r, q) {
    if (!q) return true;
    const text = [r.id, shownFault(r), r.baseline, faultText(r.fault, r.fp), r.names.join(' ')].join(' ').toLowerCase();
    return q.split(/\s+/).every((w) => text.includes(w));
  }

  function fillRow(tr, r) {
    const c = tr.cells;
    const shown = shownFault(r);
    tr._shown = shown;
    tr.dataset.fault = shown;
    tr.dataset.seq = String(r.seq);
    const params = c[1];
    params.textContent = '';
    r.names.forEach((n, i) => {
      params.appendChild(el('span', 'pn', n));
      params.appendChild(el('span', 'pv', fmt(r.p[i]) + ' ± ' + fmt(r.s[i], 2)));
    });
    c[2].textContent = '';
    c[2].appendChild(rowBadge(r, shown));
    c[3].textContent = r.fault === 'none' ? '' : fmt(r.onset ?? r.since, 5);
    c[4].textContent = r.baseline;
    c[5].textContent = r.adequate === null ? '—' : r.adequate ? 'yes' : 'no';
    c[7].textContent = r.rate.toFixed(1);
  }

  function newRow(id) {
    const tr = document.createElement('tr');
    tr.dataset.stream = id;
    const a = el('a', '', id);
    a.href = '#/stream/' + encodeURIComponent(id);
    const td = el('td');
    td.appendChild(a);
    tr.appendChild(td);
    for (const cls of ['params', '', '', '', '', 'num age', 'num']) tr.appendChild(el('td', cls));
    tr.addEventListener('click', (ev) => {
      if (ev.target.tagName !== 'A') location.hash = '#/stream/' + encodeURIComponent(id);
    });
    return tr;
  }

  function renderFleet() {
    fleet.pending = false;
    const tbody = $('#fleet tbody');
    const q = $('#filter').value.trim().toLowerCase();
    const rank = (r) => (r.fault !== 'none' ? 0 : shownFault(r) === 'cleared' ? 1 : 2);
    const ids = [...fleet.rows.keys()].sort((a, b) =>
      rank(fleet.rows.get(a)) - rank(fleet.rows.get(b)) || collator.compare(a, b));
    for (const id of ids) {
      const r = fleet.rows.get(id);
      let tr = fleet.trs.get(id);
      if (!tr) {
        tr = newRow(id);
        fleet.trs.set(id, tr);
      }
      if (tr._row !== r || tr._shown !== shownFault(r)) {
        tr._row = r;
        fillRow(tr, r);
      }
      tr.hidden = !matches(r, q);
    }
    const same = ids.length === fleet.order.length && ids.every((id, i) => id === fleet.order[i]);
    if (!same) {
      for (const id of ids) tbody.appendChild(fleet.trs.get(id));
      fleet.order = ids;
    }
    $('#fleet-empty').hidden = ids.length > 0;
    updateAges();
  }

  function updateAges() {
    const now = serverNow();
    let faulty = 0, stale = 0;
    for (const [, tr] of fleet.trs) {
      const r = tr._row;
      const age = (now - r.w) / 1000;
      tr.cells[6].textContent = age < 0.05 ? '0.0 s' : age < 100 ? age.toFixed(1) + ' s' : Math.round(age) + ' s';
      const isStale = age > staleS;
      if (isStale !== tr.classList.contains('stale')) tr.classList.toggle('stale', isStale);
      if (isStale) stale++;
      if (r.fault !== 'none') faulty++;
    }
    if (view === 'fleet') {
      $('#counts').textContent = `${fleet.trs.size} streams · ${faulty} faulty · ${stale} stale`;
    }
  }

  // ---------------------------------------------------------------- stream view
  let sv = null;

  function emptyStream(id) {
    return { id, names: [], outputs: [], tests: [], nominal: [], reference: null, alpha: null,
      hasModel: false, historyS: 300, row: null, events: [],
      t: [], p: [], s: [], f: [], fm: [], pv: [], y: [], yh: [], canvases: null, pending: false };
  }

  function openStream(id) {
    sv = emptyStream(id);
    $('#where').textContent = 'stream';
    $('#stream-title').textContent = id;
    $('#stream-state').textContent = '';
    $('#stream-summary').textContent = 'waiting for the first estimate of ' + id + '…';
    $('#plots').textContent = '';
    $('#events tbody').textContent = '';
    $('#events-empty').hidden = false;
    $('#counts').textContent = '';
    connect('/api/stream/' + encodeURIComponent(id) + '/events', (msg) => {
      if (!sv || sv.id !== id) return;
      const cols = ['p', 's', 'pv', 'y', 'yh'];
      if (msg.full) {
        Object.assign(sv, { names: msg.names, outputs: msg.outputs, tests: msg.tests,
          hasModel: msg.has_model, historyS: msg.history_s, events: [] });
        sv.t = msg.points.t.slice();
        sv.f = msg.points.f.slice();
        sv.fm = msg.points.fm.slice();
        for (const c of cols) sv[c] = msg.points[c].map((a) => a.slice());
        buildPlots();
      } else {
        sv.t.push(...msg.points.t);
        sv.f.push(...msg.points.f);
        sv.fm.push(...msg.points.fm);
        for (const c of cols) msg.points[c].forEach((a, i) => sv[c][i].push(...a));
      }
      Object.assign(sv, { nominal: msg.nominal, reference: msg.reference, alpha: msg.alpha, row: msg.row });
      sv.events.push(...msg.events);
      trimStream();
      if (msg.full || msg.events.length) renderEvents();
      if (!sv.pending) {
        sv.pending = true;
        requestAnimationFrame(renderStream);
      }
    });
  }

  // Keeps what the server keeps (its history span), so a page left open does not grow.
  function trimStream() {
    const n = sv.t.length;
    if (!n) return;
    const from = sv.t[n - 1] - sv.historyS;
    let k = 0;
    while (k < n && sv.t[k] < from) k++;
    // A clock that started over: keep only the new sequence.
    for (let i = n - 1; i > 0; i--) if (sv.t[i] < sv.t[i - 1]) { k = Math.max(k, i); break; }
    if (k === 0) return;
    sv.t.splice(0, k); sv.f.splice(0, k); sv.fm.splice(0, k);
    for (const c of ['p', 's', 'pv', 'y', 'yh']) for (const a of sv[c]) a.splice(0, k);
  }

  function addPlot(title, sub) {
    const box = el('div', 'plot');
    const head = el('div', 'title', title);
    if (sub) head.appendChild(el('span', 'sub', sub));
    box.appendChild(head);
    const canvas = el('canvas');
    box.appendChild(canvas);
    $('#plots').appendChild(box);
    return canvas;
  }

  function buildPlots() {
    $('#plots').textContent = '';
    const c = { params: [], outputs: [], adequacy: null };
    sv.names.forEach((n) => c.params.push(addPlot(n, 'p̂ ± 2 std · reference dashed · fault intervals shaded')));
    if (sv.hasModel) {
      sv.outputs.forEach((n) => c.outputs.push(addPlot(n, 'measured y (dots) · C x̂ + D u (line)')));
    } else {
      $('#plots').appendChild(el('div', 'plot note',
        'Outputs: start the dashboard with --model FILE to plot the measured outputs against C x̂ + D u.'));
    }
    if (sv.tests.length) c.adequacy = addPlot('adequacy', 'p-values of the innovation tests (log scale) · α dashed');
    sv.canvases = c;
  }

  const COLORS = ['#1f6feb', '#8250df', '#bf3989', '#0a7d8c'];

  // Runs of t where pred(i) holds: [[t0, t1], ...].
  function runs(i0, pred) {
    const out = [];
    let start = null;
    for (let i = i0; i < sv.t.length; i++) {
      if (pred(i)) {
        if (start === null) start = sv.t[i];
      } else if (start !== null) {
        out.push([start, sv.t[i]]);
        start = null;
      }
    }
    if (start !== null) out.push([start, sv.t[sv.t.length - 1]]);
    return out;
  }

  function renderStream() {
    if (!sv) return;
    sv.pending = false;
    const n = sv.t.length;
    const r = sv.row;
    if (r) {
      $('#stream-state').textContent = '';
      $('#stream-state').appendChild(badge(r.fault, r.fp));
      const params = r.names.map((name, i) => `${name} = ${fmt(r.p[i])} ± ${fmt(r.s[i], 2)}`).join('   ');
      const onset = r.fault !== 'none' && r.onset !== null ? ` · onset ${fmt(r.onset, 5)} s` : '';
      $('#stream-summary').textContent =
        `t = ${fmt(r.t, 6)} s · seq ${r.seq} · ${params} · baseline ${r.baseline}${onset} · ${r.rate.toFixed(1)} est/s`;
    }
    if (!sv.canvases || n === 0) return;
    const win = Number($('#window').value);
    const x1 = sv.t[n - 1];
    // A window longer than the history starts where the history does.
    const x0 = Math.max(x1 - win, sv.t[0]);
    let i0 = 0;
    while (i0 < n && sv.t[i0] < x0) i0++;
    const t = sv.t.slice(i0);
    const faultShades = runs(i0, (i) => sv.f[i] === 1).map(([a, b]) => ({ a, b, color: 'rgba(207,34,46,0.09)' }))
      .concat(runs(i0, (i) => sv.f[i] === 2).map(([a, b]) => ({ a, b, color: 'rgba(191,135,0,0.16)' })));

    const exposed = { stream: sv.id, window: win, t, parameters: {}, std: {}, outputs: {}, predicted: {} };
    sv.names.forEach((name, k) => {
      const p = sv.p[k].slice(i0);
      const s = sv.s[k].slice(i0);
      exposed.parameters[name] = p;
      exposed.std[name] = s;
      // While warming up p̂ is the initial guess (no std yet): not drawn, it would only stretch
      // the axis.
      const warm = s.findIndex((v) => v !== null);
      const drawn = warm < 0 ? p.map(() => null) : p.map((v, i) => (i < warm ? null : v));
      const lo = p.map((v, i) => (v === null || s[i] === null ? null : v - 2 * s[i]));
      const hi = p.map((v, i) => (v === null || s[i] === null ? null : v + 2 * s[i]));
      const named = runs(i0, (i) => (sv.fm[i] >> k) & 1).map(([a, b]) => ({ a, b, color: 'rgba(207,34,46,0.16)' }));
      const ref = sv.reference && sv.reference[k] !== null ? sv.reference[k] : null;
      const series = [
        { type: 'band', x: t, lo, hi, color: 'rgba(31,111,235,0.18)', label: '± 2 std' },
        { type: 'line', x: t, y: drawn, color: COLORS[0], width: 1.6, label: 'p̂' },
      ];
      if (ref !== null) series.push({ type: 'hline', v: ref, color: '#1a7f37', label: 'baseline ' + fmt(ref) });
      else if (sv.nominal[k] !== null && sv.nominal[k] !== undefined) {
        series.push({ type: 'hline', v: sv.nominal[k], color: '#57606a', label: 'nominal ' + fmt(sv.nominal[k]) });
      }
      drawPlot(sv.canvases.params[k], { x0, x1, series, shades: faultShades.concat(named) });
      sv.canvases.params[k].dataset.points = String(t.length);
    });
    sv.outputs.forEach((name, k) => {
      if (!sv.canvases.outputs[k]) return;
      const y = sv.y[k].slice(i0);
      const yh = sv.yh[k].slice(i0);
      exposed.outputs[name] = y;
      exposed.predicted[name] = yh;
      drawPlot(sv.canvases.outputs[k], { x0, x1, shades: faultShades, series: [
        { type: 'dots', x: t, y, color: '#424a53', label: 'y' },
        { type: 'line', x: t, y: yh, color: '#d4680f', width: 1.4, label: 'C x̂ + D u' },
      ] });
    });
    if (sv.canvases.adequacy) {
      const series = sv.tests.map((name, k) => ({
        type: 'line', x: t, y: sv.pv[k].slice(i0).map((v) => (v === null ? null : Math.max(v, 1e-6))),
        color: ['#cf222e', '#1f6feb', '#8250df', '#0a7d8c', '#bf3989'][k % 5], width: 1.2,
        label: name === 'nis' ? 'NIS' : 'whiteness ' + name,
      }));
      if (sv.alpha) series.push({ type: 'hline', v: sv.alpha, color: '#57606a', label: 'α ' + sv.alpha });
      drawPlot(sv.canvases.adequacy, { x0, x1, series, shades: faultShades, log: true, yFixed: [1e-6, 1] });
    }
    window.kfmlPlot = exposed;
  }

  function renderEvents() {
    const tbody = $('#events tbody');
    tbody.textContent = '';
    for (const e of sv.events.slice().reverse()) {
      const tr = document.createElement('tr');
      tr.appendChild(el('td', 'num', fmt(e.t, 6)));
      tr.appendChild(el('td', e.active ? 'raised' : '', e.active ? 'raised' : 'cleared'));
      tr.appendChild(el('td', '', e.kind || '—'));
      const params = Object.entries(e.parameters || {}).map(([n, d]) =>
        `${n} ${fmt(d.estimate)} (${d.deviation >= 0 ? '+' : ''}${(100 * d.deviation).toFixed(1)} %)`);
      tr.appendChild(el('td', '', params.join(', ') || (e.active ? 'none named' : '')));
      tr.appendChild(el('td', 'num', e.onset === undefined || e.onset === null ? '—' : fmt(e.onset, 6)));
      tbody.appendChild(tr);
    }
    $('#events-empty').hidden = sv.events.length > 0;
  }

  // ---------------------------------------------------------------- plotting
  // Labels with as many decimals as the tick step needs.
  function tickLabels(ticks) {
    const step = ticks.length > 1 ? Math.abs(ticks[1] - ticks[0]) : 1;
    const dec = Math.min(6, Math.max(0, -Math.floor(Math.log10(step) + 1e-9)));
    const big = ticks.some((v) => Math.abs(v) >= 1e5);
    return ticks.map((v) => (big ? v.toExponential(2) : v.toFixed(dec)));
  }

  function niceTicks(lo, hi, count) {
    const span = hi - lo;
    if (!(span > 0)) return [lo];
    const raw = span / count;
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => span / s <= count) || 10 * mag;
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
    return out;
  }

  function drawPlot(canvas, opt) {
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (!w || !h) return;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    const ctx = canvas.getContext('2d');
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const L = 62, R = 8, T = 18, B = 18;
    const pw = w - L - R, ph = h - T - B;
    const tf = opt.log ? (v) => Math.log10(v) : (v) => v;
    let lo = Infinity, hi = -Infinity;
    const see = (v) => { if (v !== null && Number.isFinite(v)) { const u = tf(v); if (u < lo) lo = u; if (u > hi) hi = u; } };
    if (opt.yFixed) { lo = tf(opt.yFixed[0]); hi = tf(opt.yFixed[1]); } else {
      for (const s of opt.series) {
        if (s.type === 'hline') see(s.v);
        else if (s.type === 'band') { s.lo.forEach(see); s.hi.forEach(see); } else s.y.forEach(see);
      }
    }
    if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
    if (hi - lo < 1e-12 * Math.max(1, Math.abs(hi))) { const m = Math.max(Math.abs(hi) * 0.01, 1e-9); lo -= m; hi += m; }
    if (!opt.yFixed) { const pad = 0.06 * (hi - lo); lo -= pad; hi += pad; }
    const X = (x) => L + ((x - opt.x0) / (opt.x1 - opt.x0 || 1)) * pw;
    const Y = (v) => T + (1 - (tf(v) - lo) / (hi - lo)) * ph;

    ctx.font = '11px system-ui, sans-serif';
    ctx.fillStyle = '#656d76';
    ctx.strokeStyle = '#eaeef2';
    ctx.lineWidth = 1;
    ctx.textAlign = 'right';
    ctx.textBaseline = 'middle';
    const yt = niceTicks(lo, hi, 4);
    const yl = tickLabels(yt);
    yt.forEach((v, i) => {
      const y = T + (1 - (v - lo) / (hi - lo)) * ph;
      ctx.beginPath(); ctx.moveTo(L, y); ctx.lineTo(L + pw, y); ctx.stroke();
      ctx.fillText(opt.log ? '1e' + v : yl[i], L - 4, y);
    });
    ctx.textAlign = 'center';
    ctx.textBaseline = 'top';
    const xt = niceTicks(opt.x0, opt.x1, 8);
    const xl = tickLabels(xt);
    xt.forEach((v, i) => {
      const x = X(v);
      ctx.beginPath(); ctx.moveTo(x, T); ctx.lineTo(x, T + ph); ctx.stroke();
      ctx.fillText(xl[i] + ' s', x, T + ph + 3);
    });
    ctx.save();
    ctx.beginPath(); ctx.rect(L, T, pw, ph); ctx.clip();
    for (const s of opt.shades || []) {
      ctx.fillStyle = s.color;
      const a = Math.max(X(s.a), L), b = Math.min(X(s.b), L + pw);
      ctx.fillRect(a, T, Math.max(b - a, 1), ph);
    }
    for (const s of opt.series) {
      ctx.strokeStyle = s.color;
      ctx.fillStyle = s.color;
      ctx.lineWidth = s.width || 1;
      ctx.setLineDash([]);
      if (s.type === 'hline') {
        ctx.setLineDash([5, 4]);
        ctx.beginPath(); ctx.moveTo(L, Y(s.v)); ctx.lineTo(L + pw, Y(s.v)); ctx.stroke();
      } else if (s.type === 'band') {
        // One polygon per run of points with both bounds.
        let i = 0;
        while (i < s.x.length) {
          while (i < s.x.length && (s.lo[i] === null || s.hi[i] === null)) i++;
          let j = i;
          while (j < s.x.length && s.lo[j] !== null && s.hi[j] !== null) j++;
          if (j > i) {
            ctx.beginPath();
            for (let k = i; k < j; k++) ctx.lineTo(X(s.x[k]), Y(s.hi[k]));
            for (let k = j - 1; k >= i; k--) ctx.lineTo(X(s.x[k]), Y(s.lo[k]));
            ctx.closePath(); ctx.fill();
          }
          i = j;
        }
      } else if (s.type === 'line') {
        ctx.beginPath();
        let pen = false;
        for (let k = 0; k < s.x.length; k++) {
          const v = s.y[k];
          if (v === null) { pen = false; continue; }
          if (pen) ctx.lineTo(X(s.x[k]), Y(v)); else ctx.moveTo(X(s.x[k]), Y(v));
          pen = true;
        }
        ctx.stroke();
      } else if (s.type === 'dots') {
        for (let k = 0; k < s.x.length; k++) {
          if (s.y[k] !== null) ctx.fillRect(X(s.x[k]) - 1, Y(s.y[k]) - 1, 2, 2);
        }
      }
    }
    ctx.restore();
    ctx.strokeStyle = '#d0d7de';
    ctx.setLineDash([]);
    ctx.strokeRect(L + 0.5, T + 0.5, pw, ph);
    // Legend along the top.
    ctx.textAlign = 'left';
    ctx.textBaseline = 'middle';
    let lx = L;
    for (const s of opt.series) {
      if (!s.label) continue;
      ctx.fillStyle = s.color;
      ctx.fillRect(lx, 6, 10, 6);
      ctx.fillStyle = '#424a53';
      ctx.fillText(s.label, lx + 13, 9);
      lx += 20 + ctx.measureText(s.label).width;
    }
  }

  // ---------------------------------------------------------------- routing
  let view = null;
  function route() {
    const m = location.hash.match(/^#\/stream\/(.+)$/);
    if (m) {
      view = 'stream';
      $('#fleet-view').hidden = true;
      $('#stream-view').hidden = false;
      openStream(decodeURIComponent(m[1]));
    } else {
      view = 'fleet';
      sv = null;
      window.kfmlPlot = undefined;
      $('#stream-view').hidden = true;
      $('#fleet-view').hidden = false;
      openFleet();
    }
  }
  window.addEventListener('hashchange', route);
  $('#filter').addEventListener('input', () => renderFleet());
  $('#window').addEventListener('change', () => { if (sv) renderStream(); });
  window.addEventListener('resize', () => { if (sv) renderStream(); });
  setInterval(() => { if (view === 'fleet') renderFleet(); }, 500);
  route();
})();
