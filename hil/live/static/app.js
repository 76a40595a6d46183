// The live page of etcs-hil: plots (uPlot) and panels fed by WS /api/stream, history by GET /api/series,
// control buttons (when /api/info says "control") calling the control API. No external network.
"use strict";
(function () {
  const MIN_FRAME_MS = 1000 / 30; // at most ~30 redraws a second
  const MAX_BUFFER = 120000; // streamed rows kept in the page; older ones come from /api/series
  const MAX_DRAW = 4000; // more rows than this in a window: the server's min/max decimation instead
  const CONTROL_TIMEOUT_MS = 30000; // a control request unanswered this long is given up (the next click goes)
  const FOLLOW_FETCH_MS = 1000; // how often a window the buffer does not hold is fetched while following
  const $ = (id) => document.getElementById(id);

  let info = {};
  let state = null;
  let buffer = null; // {name: [values]} of the streamed rows
  let runEnd = 0;
  let follow = true; // the view follows the run's end
  let paused = false; // the display is frozen (the stream is still buffered)
  let windowS = 10;
  let view = null; // {start, end, data} shown while not following (zoom, scroll back)
  let followFetch = { at: 0, data: null, start: 0, pending: false };
  let dirtyPlots = true;
  let dirtyPanels = true;
  let lastDraw = 0;
  let redraws = 0;
  let socket = null;
  let retryMs = 500;

  // -- plots -----------------------------------------------------------------------------------

  const PLOTS = [
    {
      id: "angle-plot",
      columns: ["theta", "theta_ref", "bound_low", "bound_high", "envelope_low", "envelope_high", "band_low",
        "band_high"],
      series: [
        { label: "angle", stroke: "#1f77b4", width: 2 },
        { label: "target", stroke: "#222", dash: [6, 4] },
        { label: "bound low", stroke: "#d62728" },
        { label: "bound high", stroke: "#d62728" },
        { label: "envelope low", stroke: "#ff7f0e", dash: [2, 3] },
        { label: "envelope high", stroke: "#ff7f0e", dash: [2, 3] },
        { label: "2 % band low", stroke: "rgba(44,160,44,0.8)", dash: [1, 2] },
        { label: "2 % band high", stroke: "rgba(44,160,44,0.8)", dash: [1, 2] },
      ],
      bands: [{ series: [8, 7], fill: "rgba(44,160,44,0.15)" }],
    },
    {
      id: "z1-plot",
      columns: ["z1", "barrier_low", "barrier_high"],
      series: [
        { label: "z1", stroke: "#9467bd", width: 2 },
        { label: "−k_a1", stroke: "#d62728" },
        { label: "k_b1", stroke: "#d62728" },
      ],
      bands: [{ series: [3, 2], fill: "rgba(214,39,40,0.06)" }],
    },
    {
      id: "voltage-plot",
      columns: ["u_request", "u_applied"],
      series: [
        { label: "requested", stroke: "#8c564b", width: 1.5 },
        { label: "applied", stroke: "#17becf", width: 1.5 },
      ],
    },
    {
      id: "latency-plot",
      columns: ["latency_ms"],
      series: [{ label: "latency", stroke: "#e377c2", width: 1 }],
    },
  ];
  const plots = [];

  function plotWidth(el) {
    return Math.max(300, el.clientWidth || el.parentElement.clientWidth - 24);
  }

  function makePlots() {
    for (const spec of PLOTS) {
      const el = $(spec.id);
      const opts = {
        width: plotWidth(el),
        height: 210,
        scales: { x: { time: false } },
        series: [{ label: "t [s]", value: (u, v) => (v == null ? "–" : v.toFixed(3)) }].concat(spec.series.map(
          (s) => Object.assign({ value: (u, v) => (v == null ? "–" : fmt(v)), spanGaps: false }, s))),
        bands: spec.bands || [],
        axes: [{ label: "t [s]", size: 40 }, { size: 60 }],
        cursor: { drag: { x: true, y: false, setScale: false }, sync: { key: "etcs" } },
        legend: { live: true },
        hooks: { setSelect: [onSelect] },
      };
      const empty = [[]].concat(spec.columns.map(() => []));
      const u = new uPlot(opts, empty, el);
      u.over.addEventListener("dblclick", goLive);
      plots.push({ spec, u, el });
    }
    window.addEventListener("resize", () => {
      for (const p of plots) p.u.setSize({ width: plotWidth(p.el), height: 210 });
      dirtyPlots = true;
    });
  }

  function onSelect(u) {
    if (u.select.width < 3) return;
    const a = u.posToVal(u.select.left, "x");
    const b = u.posToVal(u.select.left + u.select.width, "x");
    u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
    showHistory(Math.max(0, a), b);
  }

  function lowerBound(values, x) {
    let lo = 0;
    let hi = values.length;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (values[mid] < x) lo = mid + 1;
      else hi = mid;
    }
    return lo;
  }

  function sliceColumns(cols, from, to) {
    const out = {};
    for (const k in cols) out[k] = cols[k].slice(from, to);
    return out;
  }

  function plotData(cols, spec) {
    return [cols.t].concat(spec.columns.map((c) => cols[c] || cols.t.map(() => null)));
  }

  function currentView() {
    if (!follow) return view && view.data ? { cols: view.data, min: view.start, max: view.end } : null;
    if (!buffer || !buffer.t.length) return null;
    const first = buffer.t[0];
    const from = windowS > 0 ? lowerBound(buffer.t, runEnd - windowS) : 0;
    // The buffer holds the window when it starts before it, or holds the run from its start.
    const covers = (windowS > 0 && runEnd - windowS >= first) || first <= 1e-9;
    if (covers && buffer.t.length - from <= MAX_DRAW) {
      const min = windowS > 0 ? Math.max(0, runEnd - windowS) : 0;
      return { cols: sliceColumns(buffer, from, buffer.t.length), min, max: runEnd };
    }
    // The buffer does not hold the window, or holds too much of it: the server's decimated rows.
    fetchFollow();
    if (!followFetch.data) return null;
    const fetched = followFetch.data;
    return { cols: fetched, min: windowS > 0 ? Math.max(0, runEnd - windowS) : 0, max: runEnd };
  }

  function drawPlots() {
    const v = currentView();
    if (!v || !v.cols.t || !v.cols.t.length) return;
    for (const p of plots) {
      p.u.batch(() => {
        p.u.setData(plotData(v.cols, p.spec));
        if (v.max > v.min) p.u.setScale("x", { min: v.min, max: v.max });
      });
    }
    $("view-range").textContent = `${v.min.toFixed(2)} – ${v.max.toFixed(2)} s` +
      (follow ? "" : " (history)");
    redraws += 1;
    // What was drawn last, for scripts and the browser tests: redraws, points, the last time plotted.
    document.body.dataset.redraws = String(redraws);
    document.body.dataset.points = String(v.cols.t.length);
    document.body.dataset.plotEnd = String(v.cols.t[v.cols.t.length - 1]);
  }

  // -- history ---------------------------------------------------------------------------------

  async function fetchSeries(start, end, points) {
    const q = new URLSearchParams({ start_s: String(start), max_points: String(points) });
    if (Number.isFinite(end)) q.set("end_s", String(end));
    const r = await fetch("/api/series?" + q.toString(), { credentials: "same-origin" });
    if (!r.ok) throw new Error((await r.json()).error || r.statusText);
    return (await r.json()).columns;
  }

  function maxPoints() {
    return Math.min(20000, Math.max(200, 2 * Math.round(plotWidth($("angle-plot")))));
  }

  function fetchFollow() {
    const now = performance.now();
    if (followFetch.pending || now - followFetch.at < FOLLOW_FETCH_MS) return;
    followFetch.pending = true;
    followFetch.at = now;
    const start = windowS > 0 ? Math.max(0, runEnd - windowS) : 0;
    fetchSeries(start, Infinity, maxPoints())
      .then((cols) => { followFetch.data = cols; dirtyPlots = true; })
      .catch((e) => note(`series: ${e.message}`))
      .finally(() => { followFetch.pending = false; });
  }

  function showHistory(start, end) {
    follow = false;
    $("live").disabled = false;
    view = { start, end, data: view && view.data };
    fetchSeries(start, end, maxPoints())
      .then((cols) => {
        if (follow) return;
        view = { start, end, data: cols };
        dirtyPlots = true;
      })
      .catch((e) => note(`series: ${e.message}`));
  }

  function goLive() {
    follow = true;
    view = null;
    paused = false;
    $("pause").textContent = "Pause";
    $("live").disabled = true;
    $("scroll").value = $("scroll").max;
    followFetch.at = 0;
    dirtyPlots = true;
  }

  let scrollTimer = 0;
  function onScroll() {
    clearTimeout(scrollTimer);
    scrollTimer = setTimeout(() => {
      const end = (Number($("scroll").value) / Number($("scroll").max)) * runEnd;
      const span = windowS > 0 ? windowS : runEnd;
      showHistory(Math.max(0, end - span), Math.max(end, 1e-3));
    }, 120);
  }

  // -- panels ----------------------------------------------------------------------------------

  function fmt(v, digits) {
    if (v == null || Number.isNaN(v)) return "–";
    const d = digits == null ? 4 : digits;
    return Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(2) : v.toFixed(d);
  }

  function el(tag, text, cls) {
    const e = document.createElement(tag);
    if (text != null) e.textContent = text;
    if (cls) e.className = cls;
    return e;
  }

  function fillTable(id, rows) {
    const body = $(id).querySelector("tbody");
    body.replaceChildren(...rows.map((cells) => {
      const tr = document.createElement("tr");
      for (const c of cells) tr.appendChild(c instanceof Node ? c : el("td", c));
      return tr;
    }));
  }

  function drawPanels() {
    const s = state;
    if (!s) return;
    const verdict = $("verdict");
    const word = s.running ? s.verdict : `${s.verdict} (final)`;
    verdict.textContent = word.toUpperCase();
    verdict.className = `verdict ${s.verdict}`;
    verdict.dataset.verdict = s.verdict;
    $("t-now").textContent = s.t_s == null ? "–" : s.t_s.toFixed(3);
    $("rows").textContent = String(s.rows || 0);
    $("frames-total").textContent = String((s.monitor && s.monitor.received) || s.frames || 0);
    fillTable("checks", (s.checks || []).map((c) => {
      const mark = c.pending ? "…" : c.passed ? "✔" : "✘";
      const name = el("td", c.name, c.gating ? "gating" : "");
      const status = el("td", mark, c.pending ? "pending" : c.passed ? "pass" : "fail");
      const when = !c.passed && !c.pending && c.first_failed_s != null ? `t = ${c.first_failed_s.toFixed(3)} s` : "";
      return [name, status, el("td", when), el("td", c.message, "detail")];
    }));
    $("checks").querySelectorAll("tbody tr").forEach((tr, i) => {
      const c = s.checks[i];
      tr.dataset.check = c.name;
      tr.dataset.passed = String(c.passed);
    });
    const faults = s.faults || {};
    const box = $("faults");
    box.dataset.active = (faults.active || []).join(",");
    if (faults.active && faults.active.length) {
      box.replaceChildren(...faults.active.map((k) => el("span", k, "chip fault")));
    } else {
      box.replaceChildren(el("span", faults.note || "none", "muted"));
    }
    if (faults.last_rig_command) box.appendChild(el("div", `last rig command: ${faults.last_rig_command}`, "muted"));
    const fs = (s.ecu && s.ecu.fail_safe) || {};
    const safe = $("fail-safe");
    safe.dataset.code = fs.code == null ? "" : String(fs.code);
    safe.textContent = fs.code == null ? fs.name || "–" : `${fs.name} (code ${fs.code})`;
    safe.className = fs.safe ? "chip safe" : fs.code == null ? "muted" : "chip normal";
    const cycles = s.cycle_times || {};
    fillTable("frames", Object.entries(s.frames_per_message || {}).map(([name, n]) => {
      const c = cycles[name] || {};
      return [name, String(n), c.mean_period_ms == null ? "–" : `${fmt(c.mean_period_ms, 3)} ms`];
    }));
    $("lost").textContent = `lost frames (counter gaps): ${s.lost_frames || 0}`;
    const reasons = Object.entries(s.rejections_by_reason || {});
    fillTable("rejections", reasons.length ? reasons.map(([r, n]) => [r, String(n)]) : [["none", "0"]]);
    $("rejections").title = Object.entries(s.rejections || {}).map(([k, n]) => `${k}: ${n}`).join("\n");
    const foreign = Object.entries(s.foreign || {}).filter(([, n]) => n);
    $("foreign").textContent = foreign.length ? "outside the contract: " +
      foreign.map(([k, n]) => `${n} ${k}`).join(", ") : "";
    fillTable("jitter", Object.entries(cycles).filter(([, c]) => c.cycle_ms).map(([name, c]) => [
      name, `${fmt(c.cycle_ms, 1)} ms`, c.mean_period_ms == null ? "–" : fmt(c.mean_period_ms, 3),
      c.jitter_p99_ms == null ? "–" : fmt(c.jitter_p99_ms, 3), c.jitter_max_ms == null ? "–" : fmt(c.jitter_max_ms, 3),
      el("td", c.kept == null ? (c.note ? "n/a" : "") : c.kept ? "✔" : "✘", c.kept === false ? "fail" : ""),
    ]));
    const ref = s.reference || {};
    const pl = s.plant || {};
    $("angle-readout").textContent = `angle ${fmt(pl.angle_rad)} · target ${fmt(ref.target_rad)} · bounds ` +
      `[${fmt((ref.bounds_rad || [])[0])}, ${fmt((ref.bounds_rad || [])[1])}] · envelope ` +
      `[${fmt((ref.envelope_rad || [])[0])}, ${fmt((ref.envelope_rad || [])[1])}]`;
    const z = s.z1 || {};
    $("z1-readout").textContent = `z1 ${fmt(z.z1_rad)} · barrier [${fmt((z.barrier_rad || [])[0])}, ` +
      `${fmt((z.barrier_rad || [])[1])}]`;
    const cmd = s.command || {};
    $("voltage-readout").textContent = `requested ${fmt(cmd.request_v, 3)} V · applied ${fmt(pl.applied_v, 3)} V · ` +
      `enable ${cmd.enable == null ? "–" : cmd.enable}`;
    const ecu = s.ecu || {};
    $("latency-readout").textContent = `now ${fmt(ecu.latency_ms, 3)} · p50 ${fmt(ecu.latency_p50_ms, 3)} · ` +
      `p99 ${fmt(ecu.latency_p99_ms, 3)} · max ${fmt(ecu.latency_max_ms, 3)} ms`;
    if (info.control) drawControlState(s.control);
  }

  function drawControlState(c) {
    if (!c) return;
    if (c.error) {
      $("control-state").textContent = c.error;
      return;
    }
    const bits = [];
    if (c.clock) bits.push(c.clock);
    if (c.paused != null) bits.push(c.paused ? "paused" : "running");
    if (c.tick != null) bits.push(`tick ${c.tick}`);
    if (c.stimulus) bits.push("manual stimulus");
    $("control-state").textContent = bits.join(" · ");
    const list = $("fault-list");
    const faults = Array.isArray(c.api_faults) ? c.api_faults : [];
    list.replaceChildren(...faults.map((f) => {
      const li = el("li", `#${f.id} ${f.kind}${f.target ? " " + f.target : ""}${f.active === false ? " (ended)" : ""} `);
      const b = el("button", "Clear");
      b.type = "button";
      b.addEventListener("click", () => call("DELETE", `/api/faults/${f.id}`));
      li.appendChild(b);
      return li;
    }));
  }

  function note(text) {
    $("control-result").textContent = text;
  }

  // -- the stream ------------------------------------------------------------------------------

  function append(msg) {
    const cols = msg.columns;
    if (!cols || !cols.t) return;
    if (msg.reset || !buffer) {
      buffer = {};
      for (const k in cols) buffer[k] = [];
    }
    for (const k in cols) {
      const target = buffer[k] || (buffer[k] = []);
      for (const v of cols[k]) target.push(v);
    }
    if (buffer.t.length > MAX_BUFFER) {
      const drop = buffer.t.length - Math.floor(MAX_BUFFER * 0.75);
      for (const k in buffer) buffer[k].splice(0, drop);
    }
    if (buffer.t.length) runEnd = buffer.t[buffer.t.length - 1];
    if (follow) $("scroll").value = $("scroll").max;
    dirtyPlots = true;
  }

  function connect() {
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    socket = new WebSocket(`${scheme}${location.host}/api/stream?hz=20`);
    socket.onopen = () => {
      buffer = null; // the server's cursor starts again at the first row
      retryMs = 500;
      $("connection").textContent = "live";
      $("connection").className = "conn up";
    };
    socket.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      if (msg.type === "series") append(msg);
      else if (msg.type === "state") {
        state = msg;
        if (state.t_s != null && state.t_s > runEnd) runEnd = state.t_s;
        dirtyPanels = true;
      }
    };
    socket.onclose = (event) => {
      $("connection").textContent = event.reason ? `disconnected: ${event.reason}` : "disconnected";
      $("connection").className = "conn down";
      setTimeout(connect, retryMs);
      retryMs = Math.min(retryMs * 2, 5000);
    };
  }

  function frame(now) {
    requestAnimationFrame(frame);
    if (now - lastDraw < MIN_FRAME_MS) return;
    if (dirtyPanels) {
      dirtyPanels = false;
      lastDraw = now;
      drawPanels();
    }
    if (dirtyPlots && !(paused && follow)) {
      dirtyPlots = false;
      lastDraw = now;
      drawPlots();
    }
  }

  // -- control ---------------------------------------------------------------------------------

  // The panel's requests go one at a time, in the order clicked: each waits for the answer to
  // the one before. A browser sends concurrent requests on separate connections, and the rig
  // applies them as they arrive, so a Step then a Resume could be applied as Resume then Step
  // (a run left paused). A request unanswered after CONTROL_TIMEOUT_MS is given up, so one lost
  // answer does not hold every later click.
  let inFlight = Promise.resolve();

  function call(method, path, body) {
    const answered = inFlight.then(() => send(method, path, body));
    inFlight = answered;
    return answered;
  }

  async function send(method, path, body) {
    const init = { method, credentials: "same-origin", headers: {}, signal: AbortSignal.timeout(CONTROL_TIMEOUT_MS) };
    if (body !== undefined) {
      init.headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    try {
      const r = await fetch(path, init);
      const data = await r.json().catch(() => ({}));
      if (!r.ok) {
        note(`${method} ${path}: ${data.error || r.status}`);
        $("control-result").className = "error";
        return null;
      }
      $("control-result").className = "ok";
      note(`${method} ${path}: ${JSON.stringify(data).slice(0, 200)}`);
      return data;
    } catch (e) {
      note(`${method} ${path}: ${e.message}`);
      $("control-result").className = "error";
      return null;
    }
  }

  function numberOf(id) {
    const text = $(id).value.trim();
    return text === "" ? null : Number(text);
  }

  function setupControl() {
    $("control").hidden = false;
    const kinds = info.fault_kinds || {};
    const select = $("fault-kind");
    const groups = {};
    for (const [kind, k] of Object.entries(kinds)) {
      if (!groups[k.group]) {
        groups[k.group] = document.createElement("optgroup");
        groups[k.group].label = k.group;
        select.appendChild(groups[k.group]);
      }
      const o = el("option", kind);
      o.value = kind;
      groups[k.group].appendChild(o);
    }
    const onKind = () => {
      const k = kinds[select.value] || {};
      const targets = $("fault-target");
      targets.replaceChildren(...(k.targets || [""]).map((t) => {
        const o = el("option", t || "(none)");
        o.value = t;
        return o;
      }));
      targets.disabled = !(k.targets || []).some((t) => t);
      $("fault-param-name").textContent = k.parameter ? `${k.parameter}${k.required ? " *" : ""}` : "no parameter";
      $("fault-param").disabled = !k.parameter;
      $("fault-param").required = !!k.required;
    };
    select.addEventListener("change", onKind);
    onKind();
    $("fault-inject").addEventListener("click", () => {
      const kind = select.value;
      const k = kinds[kind] || {};
      const body = { kind };
      const target = $("fault-target").value;
      if (target) body.target = target;
      const value = numberOf("fault-param");
      if (k.parameter && value != null) body[k.parameter] = value;
      const duration = numberOf("fault-duration");
      if (duration != null) body.duration_s = duration;
      call("POST", "/api/faults", body);
    });
    $("fault-clear-all").addEventListener("click", () => call("DELETE", "/api/faults"));
    $("stimulus-set").addEventListener("click", () => {
      const body = { target_rad: numberOf("target-input"), bounds_rad: [numberOf("bounds-low"), numberOf("bounds-high")] };
      const lo = numberOf("envelope-low");
      const hi = numberOf("envelope-high");
      if (lo != null && hi != null) body.envelope_rad = [lo, hi];
      call("PUT", "/api/stimulus", body);
    });
    $("stimulus-clear").addEventListener("click", () => call("DELETE", "/api/stimulus"));
    $("sim-pause").addEventListener("click", () => call("POST", "/api/simulation/pause"));
    $("sim-resume").addEventListener("click", () => call("POST", "/api/simulation/resume"));
    $("sim-step").addEventListener("click", () => call("POST", "/api/simulation/step",
      { periods: Math.max(1, Math.round(numberOf("step-periods") || 1)) }));
    $("event-mark").addEventListener("click", () => call("POST", "/api/events", { label: $("event-label").value }));
    $("capture-start").addEventListener("click", () => call("POST", "/api/captures", { name: $("capture-name").value }));
    $("capture-stop").addEventListener("click", () =>
      call("DELETE", `/api/captures/${encodeURIComponent($("capture-name").value)}`));
  }

  // -- start -----------------------------------------------------------------------------------

  async function start() {
    makePlots();
    $("window").addEventListener("change", () => {
      windowS = Number($("window").value);
      followFetch = { at: 0, data: null, start: 0, pending: false };
      if (!follow && view) {
        const span = windowS > 0 ? windowS : runEnd;
        showHistory(Math.max(0, view.end - span), view.end);
      }
      dirtyPlots = true;
    });
    $("pause").addEventListener("click", () => {
      paused = !paused;
      $("pause").textContent = paused ? "Resume" : "Pause";
      $("live").disabled = !paused && follow;
      dirtyPlots = true;
    });
    $("live").addEventListener("click", goLive);
    $("scroll").addEventListener("input", onScroll);
    try {
      const r = await fetch("/api/info", { credentials: "same-origin" });
      info = await r.json();
    } catch (e) {
      info = {};
    }
    $("mode").textContent = info.mode || "live";
    if (info.scenario) $("scenario-name").textContent = `scenario ${info.scenario}`;
    document.title = `etcs-hil ${info.mode || "live"}${info.scenario ? " – " + info.scenario : ""}`;
    if (info.control) setupControl();
    connect();
    requestAnimationFrame(frame);
  }

  start();
})();
