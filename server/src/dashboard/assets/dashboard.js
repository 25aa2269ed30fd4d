// e3pose live dashboard (plain JS + canvas, no dependencies).
// A bearer token, when the server wants one, comes in the URL fragment
// (/dashboard#token=...): fragments are never sent to the server or logged.
// Every request carries it as an Authorization header, so the live stream
// is read with fetch() and parsed here (EventSource cannot set headers).
'use strict';

(() => {
  const token = new URLSearchParams(location.hash.slice(1)).get('token');
  const headers = token ? { Authorization: 'Bearer ' + token } : {};
  const STATUSES = ['OK', 'LOW_CONFIDENCE', 'FALLBACK', 'ERROR', 'INVALID_INPUT'];
  const STATUS_COLOUR = { OK: '#3fb950', LOW_CONFIDENCE: '#d29922', FALLBACK: '#db6d28', ERROR: '#f85149', INVALID_INPUT: '#a371f7' };
  const AXIS_COLOUR = ['#ff5555', '#50fa7b', '#4aa3ff'];
  const MASK_COLOUR = '#ffd866';
  const STAGES = [
    ['queue', '#6e7681'], ['decode', '#a5d6ff'], ['preprocess', '#7ee787'],
    ['segment', '#d2a8ff'], ['crop', '#ffa657'], ['rotate', '#ff7b72'],
  ];
  const CHART_POINTS = 200;

  const state = {
    follow: true, session: null, points: [], counts: null, slices: null, coverage: null,
    budget: 1000, loading: false, queued: [], known: new Set(),
  };
  const $ = (id) => document.getElementById(id);

  async function api(path) {
    const r = await fetch(path, { headers, cache: 'no-store' });
    if (!r.ok) throw new Error(`${path}: HTTP ${r.status}`);
    return r.json();
  }

  function setConnection(on, why) {
    const el = $('connection');
    el.textContent = on ? 'live' : (why ? `disconnected: ${why}` : 'reconnecting…');
    el.className = 'badge ' + (on ? 'badge-on' : 'badge-off');
  }

  // ---- sessions --------------------------------------------------------
  async function loadSessions() {
    const s = await api('/dashboard/api/sessions');
    state.budget = s.budget_ms;
    $('model').textContent = `model ${s.model_id} · ${s.backend} · budget ${s.budget_ms} ms`;
    const picker = $('session-picker');
    const chosen = picker.value;
    picker.length = 1;
    for (const t of s.sessions) {
      state.known.add(t.id);
      const o = document.createElement('option');
      o.value = t.id;
      o.textContent = `${t.id.slice(0, 8)} · ${t.exchanges} navigators · ${t.open ? 'open' : 'ended'}`;
      picker.appendChild(o);
    }
    picker.value = chosen;
    if (state.follow && s.sessions.length && s.sessions[0].id !== state.session) {
      await loadSession(s.sessions[0].id);
    }
  }

  async function loadSession(id) {
    state.session = id;
    state.loading = true;
    state.queued = [];
    try {
      const s = await api('/dashboard/api/session/' + encodeURIComponent(id));
      if (state.session !== id) return;
      state.budget = s.budget_ms;
      state.points = s.trace.points;
      state.counts = s.trace.counts;
      state.slices = s.slices;
      state.coverage = s.coverage;
    } finally {
      state.loading = false;
    }
    const last = state.points.length ? state.points[state.points.length - 1].unix_ms : -Infinity;
    for (const ev of state.queued) {
      if (ev.kind === 'exchange' && ev.data.point.unix_ms <= last) continue;
      apply(ev);
    }
    state.queued = [];
    renderAll();
  }

  $('session-picker').addEventListener('change', (e) => {
    const id = e.target.value;
    state.follow = id === '';
    if (id) loadSession(id).catch(showError);
    else loadSessions().catch(showError);
  });

  function showError(e) { setConnection(false, e.message); }

  // ---- live stream -----------------------------------------------------
  function parseBlock(block) {
    let kind = 'message';
    const data = [];
    for (const line of block.split('\n')) {
      if (line.startsWith(':')) continue;
      const colon = line.indexOf(':');
      const field = colon < 0 ? line : line.slice(0, colon);
      let value = colon < 0 ? '' : line.slice(colon + 1);
      if (value.startsWith(' ')) value = value.slice(1);
      if (field === 'event') kind = value;
      else if (field === 'data') data.push(value);
    }
    if (!data.length) return null;
    return { kind, data: JSON.parse(data.join('\n')) };
  }

  async function stream() {
    let wait = 500;
    for (;;) {
      try {
        const r = await fetch('/dashboard/events', { headers, cache: 'no-store' });
        if (!r.ok) throw new Error(`HTTP ${r.status}`);
        setConnection(true);
        wait = 500;
        const reader = r.body.getReader();
        const decoder = new TextDecoder();
        let buf = '';
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buf += decoder.decode(value, { stream: true }).replace(/\r\n?/g, '\n');
          let cut;
          while ((cut = buf.indexOf('\n\n')) >= 0) {
            const ev = parseBlock(buf.slice(0, cut));
            buf = buf.slice(cut + 2);
            if (ev) handle(ev);
          }
        }
        setConnection(false);
      } catch (e) {
        setConnection(false, e.message);
      }
      await new Promise((r) => setTimeout(r, wait));
      wait = Math.min(wait * 2, 5000);
    }
  }

  function handle(ev) {
    if (ev.kind === 'hello') {
      state.budget = ev.data.budget_ms;
      // Catch up on what happened while disconnected.
      if (state.session) loadSession(state.session).catch(showError);
      loadSessions().catch(showError);
      return;
    }
    if (ev.kind === 'lagged') {
      if (state.session) loadSession(state.session).catch(showError);
      return;
    }
    const id = ev.data.session;
    if (!state.known.has(id)) {
      state.known.add(id);
      loadSessions().catch(showError);
      return;
    }
    if (id !== state.session) {
      if (state.follow && ev.kind === 'exchange') loadSession(id).catch(showError);
      return;
    }
    if (state.loading) { state.queued.push(ev); return; }
    apply(ev);
    if (ev.kind === 'exchange') { renderLatest(); renderCharts(); }
    else if (ev.kind === 'coverage') renderCoverage();
    else renderViews();
  }

  function apply(ev) {
    if (ev.kind === 'exchange') {
      state.points.push(ev.data.point);
      state.counts = ev.data.counts;
    } else if (ev.kind === 'slices') {
      state.slices = ev.data;
    } else if (ev.kind === 'coverage') {
      state.coverage = ev.data;
    }
  }

  // ---- rendering -------------------------------------------------------
  function renderAll() { renderLatest(); renderViews(); renderCharts(); renderCoverage(); }

  const REASON_TEXT = {
    REACQUIRE_REASON_COVERAGE_GAP: 'fills a coverage gap',
    REACQUIRE_REASON_LOW_CONFIDENCE: 'prescribed on low confidence',
    REACQUIRE_REASON_MOTION: 'head moved before it',
    REACQUIRE_REASON_MISPLACED: 'landed off its planned place',
  };

  function renderCoverage() {
    const cov = state.coverage;
    const canvas = $('coverage-map');
    const ctx = canvas.getContext('2d');
    ctx.fillStyle = '#000';
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    const list = $('coverage-list');
    list.replaceChildren();
    $('coverage-index').textContent = cov ? String(cov.index) : '–';
    $('coverage-note').textContent = cov ? cov.note : '';
    if (!cov || !cov.view) {
      $('coverage-gap').textContent = 'no trusted brain yet';
      return;
    }
    const v = cov.view;
    $('coverage-gap').textContent = cov.coverage_gap == null ? 'gap unknown'
      : `${(100 * cov.coverage_gap).toFixed(1)}% of the brain uncovered, ${cov.slices_acquired} slices placed`;
    const scale = Math.min((canvas.width - 60) / v.cols, (canvas.height - 20) / v.rows);
    const x0 = 50, y0 = 10;
    for (let r = 0; r < v.rows; r++) {
      for (let c = 0; c < v.cols; c++) {
        const u = v.uncovered[r * v.cols + c];
        if (u < 0) continue;
        ctx.fillStyle = u > 0 ? `rgb(${Math.round(120 + 135 * u)},40,40)` : '#3a6b45';
        ctx.fillRect(x0 + c * scale, y0 + r * scale, Math.ceil(scale), Math.ceil(scale));
      }
    }
    const listed = new Set(cov.listed.map((s) => s.slice_index));
    ctx.font = '11px sans-serif';
    ctx.textAlign = 'right';
    v.planned_mm.forEach((mm, k) => {
      const y = y0 + ((mm - v.normal_origin_mm) / v.cell_mm) * scale;
      if (y < y0 || y > y0 + v.rows * scale) return;
      ctx.strokeStyle = listed.has(k) ? '#4aa3ff' : '#8b95a3';
      ctx.lineWidth = listed.has(k) ? 2 : 1;
      ctx.beginPath();
      ctx.moveTo(x0 - (listed.has(k) ? 30 : 8), y);
      ctx.lineTo(listed.has(k) ? x0 + v.cols * scale : x0, y);
      ctx.stroke();
      if (listed.has(k)) { ctx.fillStyle = '#4aa3ff'; ctx.fillText(String(k), x0 - 32, y + 4); }
    });
    for (const s of cov.listed) {
      const li = document.createElement('li');
      const why = REASON_TEXT[s.reason] || s.reason;
      li.textContent = `slice ${s.slice_index}: ${why}` +
        (s.restores_fraction > 0 ? ` (${(100 * s.restores_fraction).toFixed(1)}% of the brain)` : '') +
        (s.misplaced_mm != null && s.restores_fraction === 0 ? ` (${s.misplaced_mm.toFixed(1)} mm)` : '');
      list.appendChild(li);
    }
    if (!cov.listed.length) {
      const li = document.createElement('li');
      li.textContent = 'nothing to re-acquire';
      list.appendChild(li);
    }
  }

  function fmt(v, digits, unit) { return v == null ? '–' : `${v.toFixed(digits)}${unit === '°' ? '' : ' '}${unit}`; }

  function renderLatest() {
    const p = state.points[state.points.length - 1];
    $('session-id').textContent = state.session || '–';
    $('slice-index').textContent = p ? String(p.index) : '–';
    const st = $('latest-status');
    st.textContent = p ? p.status : '–';
    st.className = 'badge' + (p ? ' st-' + p.status : '');
    $('latest-time').textContent = p ? new Date(p.unix_ms).toLocaleTimeString() : '–';
    $('latest-latency').textContent = p && p.timings_ms ? fmt(p.timings_ms.total, 0, 'ms') : '–';
    $('latest-rotation').textContent = p && p.rotation_deg ? fmt(p.rotation_deg.from_first, 1, '°') : '–';
    $('latest-displacement').textContent = p ? fmt(p.displacement_mm, 1, 'mm') : '–';
    $('latest-brain').textContent = p && p.brain_volume_ml > 0 ? fmt(p.brain_volume_ml, 0, 'ml') : '–';
    $('latest-miss').textContent = p && p.p_error_over_30 != null ? fmt(100 * p.p_error_over_30, 0, '%') : '–';
    $('latest-source').textContent = p && p.pose_source ? p.pose_source.replace(/^POSE_SOURCE_/, '').toLowerCase() : '–';
    $('latest-reason').textContent = p && p.reason ? p.reason : '';
    const counts = $('status-counts');
    counts.textContent = '';
    for (const s of STATUSES) {
      const box = document.createElement('div');
      box.className = 'count';
      box.dataset.status = s;
      const n = document.createElement('b');
      n.textContent = state.counts ? String(state.counts[s]) : '0';
      n.style.color = STATUS_COLOUR[s];
      box.appendChild(n);
      box.appendChild(document.createTextNode(s.replace('_', ' ').toLowerCase()));
      counts.appendChild(box);
    }
  }

  function bytes(b64) {
    const s = atob(b64);
    const out = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
    return out;
  }

  const DEPTH_AXIS = { axial: 'S', coronal: 'P', sagittal: 'R' };

  function renderViews() {
    const snap = state.slices;
    $('views-index').textContent = snap ? String(snap.index) : '–';
    $('views-centre').textContent = snap ? snap.centred_on : 'brain centre';
    for (const name of ['axial', 'coronal', 'sagittal']) {
      const canvas = $('view-' + name);
      const ctx = canvas.getContext('2d');
      ctx.fillStyle = '#000';
      ctx.fillRect(0, 0, canvas.width, canvas.height);
      const v = snap && snap.views.find((x) => x.name === name);
      if (!v) {
        ctx.fillStyle = '#8b95a3';
        ctx.font = '14px sans-serif';
        ctx.textAlign = 'center';
        ctx.fillText('waiting for a navigator', canvas.width / 2, canvas.height / 2);
        continue;
      }
      drawView(ctx, canvas, v, snap.axis_length_mm);
    }
  }

  function drawView(ctx, canvas, v, axisMm) {
    const gray = bytes(v.gray);
    const outline = bytes(v.outline);
    const img = new ImageData(v.width, v.height);
    for (let i = 0; i < gray.length; i++) {
      img.data[4 * i] = img.data[4 * i + 1] = img.data[4 * i + 2] = gray[i];
      img.data[4 * i + 3] = 255;
    }
    const off = document.createElement('canvas');
    off.width = v.width;
    off.height = v.height;
    off.getContext('2d').putImageData(img, 0, 0);
    const s = Math.min(canvas.width / v.width, canvas.height / v.height);
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(off, 0, 0, v.width * s, v.height * s);
    ctx.fillStyle = MASK_COLOUR;
    for (let i = 0; i < outline.length; i++) {
      if (outline[i]) ctx.fillRect((i % v.width) * s, Math.floor(i / v.width) * s, Math.max(s, 1), Math.max(s, 1));
    }
    if (v.head_px && v.axes_px) {
      const [hx, hy] = [v.head_px[0] * s, v.head_px[1] * s];
      v.axes_px.forEach((a, k) => arrow(ctx, hx, hy, hx + a[0] * s, hy + a[1] * s, AXIS_COLOUR[k], 'xyz'[k]));
      ctx.fillStyle = '#fff';
      ctx.beginPath();
      ctx.arc(hx, hy, 3, 0, 2 * Math.PI);
      ctx.fill();
    }
    // Patient directions at the edges, the slice position, a 50 mm bar.
    ctx.font = 'bold 15px sans-serif';
    ctx.fillStyle = '#ffffff';
    ctx.textAlign = 'center';
    ctx.textBaseline = 'middle';
    const [l, r, t, b] = v.edges;
    ctx.fillText(l, 10, canvas.height / 2);
    ctx.fillText(r, canvas.width - 10, canvas.height / 2);
    ctx.fillText(t, canvas.width / 2, 12);
    ctx.fillText(b, canvas.width / 2, canvas.height - 12);
    ctx.font = '12px sans-serif';
    ctx.textAlign = 'left';
    const d = v.depth_mm;
    ctx.fillText(`${DEPTH_AXIS[v.name]} ${d >= 0 ? '+' : '−'}${Math.abs(d).toFixed(1)} mm`, 6, 12);
    const bar = (50 / v.pixel_mm) * s;
    ctx.fillRect(8, canvas.height - 30, bar, 3);
    ctx.fillText('50 mm', 8, canvas.height - 40);
  }

  function arrow(ctx, x0, y0, x1, y1, colour, label) {
    const len = Math.hypot(x1 - x0, y1 - y0);
    ctx.strokeStyle = ctx.fillStyle = colour;
    ctx.lineWidth = 2.5;
    if (len < 4) {
      // Along the view's normal: a ring says "out of plane".
      ctx.beginPath();
      ctx.arc(x0, y0, 7, 0, 2 * Math.PI);
      ctx.stroke();
      return;
    }
    ctx.beginPath();
    ctx.moveTo(x0, y0);
    ctx.lineTo(x1, y1);
    ctx.stroke();
    const a = Math.atan2(y1 - y0, x1 - x0);
    ctx.beginPath();
    ctx.moveTo(x1, y1);
    ctx.lineTo(x1 - 9 * Math.cos(a - 0.4), y1 - 9 * Math.sin(a - 0.4));
    ctx.lineTo(x1 - 9 * Math.cos(a + 0.4), y1 - 9 * Math.sin(a + 0.4));
    ctx.closePath();
    ctx.fill();
    ctx.font = 'bold 13px sans-serif';
    ctx.textAlign = 'center';
    ctx.textBaseline = 'middle';
    ctx.fillText(label, x1 + 10 * Math.cos(a), y1 + 10 * Math.sin(a));
  }

  // ---- charts ----------------------------------------------------------
  function frame(canvas, title, ylabel, xs, ymin, ymax) {
    const ctx = canvas.getContext('2d');
    const W = canvas.width, H = canvas.height;
    const box = { l: 56, r: W - 12, t: 44, b: H - 40 };
    ctx.clearRect(0, 0, W, H);
    ctx.fillStyle = '#e6e9ee';
    ctx.font = '600 13px sans-serif';
    ctx.textAlign = 'left';
    ctx.textBaseline = 'alphabetic';
    ctx.fillText(title, box.l, 16);
    // Half a navigator of margin each side, so the first bar clears the axis.
    const [x0, x1] = xs.length ? [xs[0] - 0.5, Math.max(xs[xs.length - 1], xs[0] + 1) + 0.5] : [-0.5, 1.5];
    const X = (x) => box.l + ((x - x0) / (x1 - x0)) * (box.r - box.l);
    const Y = (y) => box.b - ((y - ymin) / (ymax - ymin)) * (box.b - box.t);
    ctx.strokeStyle = '#39424e';
    ctx.fillStyle = '#8b95a3';
    ctx.font = '11px sans-serif';
    ctx.lineWidth = 1;
    const step = niceStep((ymax - ymin) / 5);
    ctx.textAlign = 'right';
    ctx.textBaseline = 'middle';
    for (let y = Math.ceil(ymin / step) * step; y <= ymax + 1e-9; y += step) {
      ctx.beginPath();
      ctx.moveTo(box.l, Y(y));
      ctx.lineTo(box.r, Y(y));
      ctx.stroke();
      ctx.fillText(String(+y.toFixed(6)), box.l - 6, Y(y));
    }
    const xstep = Math.max(1, niceStep((x1 - x0) / 8));
    ctx.textAlign = 'center';
    ctx.textBaseline = 'top';
    for (let x = Math.ceil(x0 / xstep) * xstep; x <= x1; x += xstep) ctx.fillText(String(x), X(x), box.b + 5);
    ctx.fillText('navigator index', (box.l + box.r) / 2, H - 16);
    ctx.save();
    ctx.translate(14, (box.t + box.b) / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.fillText(ylabel, 0, -6);
    ctx.restore();
    return { ctx, X, Y, box };
  }

  function niceStep(raw) {
    if (!(raw > 0)) return 1;
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    const m = raw / p;
    return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
  }

  function legend(ctx, box, items) {
    ctx.font = '11px sans-serif';
    ctx.textAlign = 'left';
    ctx.textBaseline = 'middle';
    let x = box.l;
    for (const [name, colour, dashed] of items) {
      ctx.strokeStyle = ctx.fillStyle = colour;
      ctx.lineWidth = 2;
      ctx.setLineDash(dashed ? [5, 3] : []);
      ctx.beginPath();
      ctx.moveTo(x, 32);
      ctx.lineTo(x + 16, 32);
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillStyle = '#c9d1d9';
      ctx.fillText(name, x + 20, 32);
      x += 28 + ctx.measureText(name).width;
    }
  }

  function renderCharts() {
    const pts = state.points.slice(-CHART_POINTS);
    renderRotation(pts);
    renderLatency(pts);
  }

  function renderRotation(pts) {
    const canvas = $('chart-rotation');
    const rot = pts.filter((p) => p.rotation_deg);
    const series = [
      ['angle from first pose', '#e6e9ee', (p) => p.rotation_deg.from_first],
      ['about L', '#ff9e64', (p) => p.rotation_deg.about_lps[0]],
      ['about P', '#bb9af7', (p) => p.rotation_deg.about_lps[1]],
      ['about S', '#7dcfff', (p) => p.rotation_deg.about_lps[2]],
    ];
    let lo = 0, hi = 5;
    for (const p of rot) for (const [, , f] of series) { lo = Math.min(lo, f(p)); hi = Math.max(hi, f(p)); }
    const pad = (hi - lo) * 0.08;
    const { ctx, X, Y, box } = frame(canvas, 'Head rotation since the first pose of the session', 'degrees',
      pts.map((p) => p.index), lo - pad, hi + pad);
    for (const [, colour, f] of series) {
      ctx.strokeStyle = colour;
      ctx.lineWidth = 1.8;
      ctx.beginPath();
      rot.forEach((p, i) => (i ? ctx.lineTo(X(p.index), Y(f(p))) : ctx.moveTo(X(p.index), Y(f(p)))));
      ctx.stroke();
    }
    // Each navigator's status on the angle line.
    for (const p of rot) {
      ctx.fillStyle = STATUS_COLOUR[p.status] || '#fff';
      ctx.beginPath();
      ctx.arc(X(p.index), Y(p.rotation_deg.from_first), 3, 0, 2 * Math.PI);
      ctx.fill();
    }
    legend(ctx, box, series.map(([n, c]) => [n, c]));
    ctx.fillStyle = '#8b95a3';
    ctx.textAlign = 'right';
    ctx.fillText('dot colour = reply status', box.r, 16);
  }

  function renderLatency(pts) {
    const canvas = $('chart-latency');
    const budget = state.budget;
    let hi = budget * 1.15;
    for (const p of pts) if (p.timings_ms) hi = Math.max(hi, p.timings_ms.total * 1.08);
    const { ctx, X, Y, box } = frame(canvas, 'Reply latency per stage (stacked)', 'milliseconds',
      pts.map((p) => p.index), 0, hi);
    const xs = pts.map((p) => p.index);
    const span = xs.length > 1 ? (X(xs[xs.length - 1]) - X(xs[0])) / (xs.length - 1) : (box.r - box.l) / 3;
    const w = Math.max(1, Math.min(40, span * 0.7));
    for (const p of pts) {
      const x = X(p.index) - w / 2;
      if (!p.timings_ms) {
        ctx.fillStyle = STATUS_COLOUR[p.status] || '#fff';
        ctx.fillRect(x, box.b - 4, w, 4);
        continue;
      }
      let y = 0;
      for (const [stage, colour] of STAGES) {
        const v = p.timings_ms[stage] || 0;
        ctx.fillStyle = colour;
        ctx.fillRect(x, Y(y + v), w, Y(y) - Y(y + v));
        y += v;
      }
      // The end-to-end total, which also holds the gaps between stages.
      ctx.fillStyle = '#ffffff';
      ctx.fillRect(x, Y(p.timings_ms.total) - 1, w, 2);
    }
    ctx.strokeStyle = '#f85149';
    ctx.lineWidth = 1.5;
    ctx.setLineDash([6, 4]);
    ctx.beginPath();
    ctx.moveTo(box.l, Y(budget));
    ctx.lineTo(box.r, Y(budget));
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = '#f85149';
    ctx.textAlign = 'right';
    ctx.textBaseline = 'bottom';
    ctx.font = '11px sans-serif';
    ctx.fillText(`budget ${budget} ms`, box.r, Y(budget) - 2);
    legend(ctx, box, [...STAGES, ['total', '#ffffff']]);
  }

  renderAll();
  loadSessions().catch(showError);
  stream();
})();
