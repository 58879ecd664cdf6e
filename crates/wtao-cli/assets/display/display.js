// wtao display: draws /api/update (the library's wtao::live::display::Update) about 20 times a
// second. Maps on plain canvases; time series and PSDs with uPlot (vendored, see README.md here).
"use strict";

const $ = (id) => document.getElementById(id);
const TWEETER = "#4fa3ff", WOOFER = "#ff8a5b", RESIDUAL = "#e6e9ee", SLOPE = "#b78cff";
const PERIOD_MS = 50;            // at most 20 updates per second
const params = new URLSearchParams(location.search);
// The run's secret, printed in the URL by `wtao display`: every /api/ request carries it.
const TOKEN = params.get("token") || "";
const api = (path, options = {}) =>
  fetch(path, { ...options, headers: { ...(options.headers || {}), "X-Wtao-Token": TOKEN } });

let info = null;                  // /api/info
let index = 0;                    // replay: the row shown
let playing = true;
let charts = {};
const renders = [];               // times of the last second's renders

const fmt = (v, d) => (v === null || v === undefined || !isFinite(v)) ? "–" : Number(v).toFixed(d);

// ---------- maps ----------

// Diverging colour map, -1 … 1 → blue, near-black, red (readable on a dark background).
function diverging(x) {
  const t = Math.max(-1, Math.min(1, x));
  const a = Math.abs(t);
  const lo = [40, 44, 52];
  const hi = t < 0 ? [70, 150, 255] : [255, 95, 70];
  const c = lo.map((l, i) => Math.round(l + (hi[i] - l) * Math.sqrt(a)));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

function drawMirror(id, mirror, frame) {
  const cv = $(id), ctx = cv.getContext("2d");
  const n = mirror.side, cell = cv.width / n;
  let scale = 0;
  frame.map_um.forEach((v, s) => { if (mirror.sites[s] >= 0) scale = Math.max(scale, Math.abs(v)); });
  if (scale === 0) scale = 1e-3;
  ctx.fillStyle = "#101318";
  ctx.fillRect(0, 0, cv.width, cv.height);
  for (let s = 0; s < n * n; s++) {
    if (mirror.sites[s] < 0) continue;
    const x = (s % n) * cell, y = Math.floor(s / n) * cell;
    ctx.fillStyle = diverging(frame.map_um[s] / scale);
    ctx.fillRect(x + 0.5, y + 0.5, cell - 1, cell - 1);
  }
  ctx.strokeStyle = "#ffe14d";
  ctx.lineWidth = Math.max(1.5, cell / 8);
  for (const s of frame.saturated) {
    const x = (s % n) * cell, y = Math.floor(s / n) * cell;
    ctx.strokeRect(x + 1.5, y + 1.5, cell - 3, cell - 3);
    ctx.beginPath(); ctx.moveTo(x + 3, y + 3); ctx.lineTo(x + cell - 3, y + cell - 3); ctx.stroke();
  }
  drawBar(id + "-bar", scale);
}

function drawBar(id, scale) {
  const cv = $(id), ctx = cv.getContext("2d");
  ctx.clearRect(0, 0, cv.width, cv.height);
  const w = cv.width - 20;
  for (let i = 0; i < w; i++) {
    ctx.fillStyle = diverging((i / (w - 1)) * 2 - 1);
    ctx.fillRect(10 + i, 0, 1, 12);
  }
  ctx.fillStyle = "#aab2bd";
  ctx.font = "12px system-ui, sans-serif";
  ctx.textAlign = "left"; ctx.fillText(`−${fmt(scale, 3)} µm`, 10, 28);
  ctx.textAlign = "center"; ctx.fillText("0", cv.width / 2, 28);
  ctx.textAlign = "right"; ctx.fillText(`+${fmt(scale, 3)} µm`, cv.width - 10, 28);
  ctx.textAlign = "left";
}

function drawSlopes(u) {
  const g = info.geometry, cv = $("slopes"), ctx = cv.getContext("2d");
  const n = g.lenslets, cell = cv.width / n;
  ctx.fillStyle = "#101318";
  ctx.fillRect(0, 0, cv.width, cv.height);
  if (u.camera) {
    const w = u.camera.width, img = ctx.createImageData(w, w);
    u.camera.pixels.forEach((p, i) => {
      img.data[4 * i] = p; img.data[4 * i + 1] = p; img.data[4 * i + 2] = p; img.data[4 * i + 3] = 255;
    });
    const off = document.createElement("canvas");
    off.width = w; off.height = w;
    off.getContext("2d").putImageData(img, 0, 0);
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(off, 0, 0, cv.width, cv.height);
  }
  let max = 0;
  for (let j = 0; j < g.valid.length; j++) {
    max = Math.max(max, Math.hypot(u.slopes_x_urad[j], u.slopes_y_urad[j]));
  }
  // The longest arrow is 0.9 of a subaperture, rounded to a 1-2-5 scale.
  const unit = nice(max / 0.9 || 1);
  ctx.lineWidth = 1.3;
  for (let j = 0; j < g.valid.length; j++) {
    const k = g.valid[j], cx = (k % n + 0.5) * cell, cy = (Math.floor(k / n) + 0.5) * cell;
    if (!u.camera) {
      ctx.fillStyle = "#232831";
      ctx.fillRect(cx - cell / 2 + 0.5, cy - cell / 2 + 0.5, cell - 1, cell - 1);
    }
    const dx = u.slopes_x_urad[j] / unit * cell, dy = u.slopes_y_urad[j] / unit * cell;
    arrow(ctx, cx - dx / 2, cy - dy / 2, cx + dx / 2, cy + dy / 2, cell);
  }
  $("slopes-legend").textContent =
    `arrow of one subaperture = ${unit} µrad · ${g.valid.length} valid of ${n}×${n}` +
    (u.camera ? ` · camera 0–${fmt(u.camera.max, 0)}` : "");
}

function nice(x) {
  const p = Math.pow(10, Math.floor(Math.log10(x))), m = x / p;
  return (m <= 1 ? 1 : m <= 2 ? 2 : m <= 5 ? 5 : 10) * p;
}

function arrow(ctx, x0, y0, x1, y1, cell) {
  ctx.strokeStyle = "#9be39b"; ctx.fillStyle = "#9be39b";
  ctx.beginPath(); ctx.moveTo(x0, y0); ctx.lineTo(x1, y1); ctx.stroke();
  const len = Math.hypot(x1 - x0, y1 - y0);
  if (len < 2) return;
  const h = Math.min(cell * 0.25, len * 0.4), a = Math.atan2(y1 - y0, x1 - x0);
  ctx.beginPath();
  ctx.moveTo(x1, y1);
  ctx.lineTo(x1 - h * Math.cos(a - 0.45), y1 - h * Math.sin(a - 0.45));
  ctx.lineTo(x1 - h * Math.cos(a + 0.45), y1 - h * Math.sin(a + 0.45));
  ctx.closePath(); ctx.fill();
}

// ---------- charts ----------

const AXIS = { stroke: "#aab2bd", grid: { stroke: "#2b3038" }, ticks: { stroke: "#2b3038" } };

// Chart width: the panel's, less its padding.
const widthOf = (el) => Math.max(280, el.parentElement.clientWidth - 18);

function timeChart(el, yLabel, series, extraAxes) {
  const opts = {
    width: widthOf(el), height: 190,
    scales: { x: { time: false } },
    axes: [{ ...AXIS, label: "time before this frame (s)" }, { ...AXIS, label: yLabel, size: 60 }]
      .concat(extraAxes || []),
    series: [{ label: "t (s)", value: (u, v) => fmt(v, 3) }].concat(series),
    legend: { live: true },
    cursor: { drag: { x: false, y: false } },
  };
  return new uPlot(opts, [[], ...series.map(() => [])], el);
}

function psdChart(el) {
  const crossover = info.geometry.crossover_hz;
  const opts = {
    width: widthOf(el), height: 250,
    // x from the decade below the lowest frequency to the Nyquist rate (not the next decade).
    scales: { x: { time: false, distr: 3, range: (u, min, max) => [Math.pow(10, Math.floor(Math.log10(min))), max] },
              y: { distr: 3 } },
    axes: [{ ...AXIS, label: "frequency (Hz)" },
           { ...AXIS, label: "PSD (nm² / Hz)", size: 70, values: (u, v) => v.map((x) => (x == null ? "" : x.toExponential(0))) }],
    series: [{ label: "f (Hz)", value: (u, v) => fmt(v, 1) },
             { label: "woofer (nm²/Hz)", stroke: WOOFER, width: 2, points: { show: false }, value: (u, v) => (v == null ? "–" : v.toExponential(2)) },
             { label: "tweeter (nm²/Hz)", stroke: TWEETER, width: 2, points: { show: false }, value: (u, v) => (v == null ? "–" : v.toExponential(2)) }],
    hooks: { draw: [(u) => {
      if (!crossover) return;
      const x = u.valToPos(crossover, "x", true), ctx = u.ctx;
      ctx.save();
      ctx.strokeStyle = "#ffe14d"; ctx.setLineDash([6, 4]); ctx.lineWidth = 1.5;
      ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height); ctx.stroke();
      ctx.setLineDash([]); ctx.fillStyle = "#ffe14d"; ctx.font = `${12 * devicePixelRatio}px sans-serif`;
      ctx.fillText(`design crossover ${crossover.toFixed(1)} Hz`, x + 6, u.bbox.top + 16 * devicePixelRatio);
      ctx.restore();
    }] },
  };
  return new uPlot(opts, [[], [], []], el);
}

function makeCharts() {
  const known = info.residual_known;
  charts.rms = timeChart($("chart-rms"), known ? "residual RMS (nm)" : "slope RMS (µrad)",
    known ? [{ label: "residual (nm)", stroke: RESIDUAL, width: 1.5, value: (u, v) => fmt(v, 2) },
             { label: "slopes (µrad)", stroke: SLOPE, width: 1, scale: "urad", value: (u, v) => fmt(v, 3) }]
          : [{ label: "slopes (µrad)", stroke: SLOPE, width: 1.5, value: (u, v) => fmt(v, 3) }],
    known ? [{ ...AXIS, scale: "urad", side: 1, label: "slope RMS (µrad)", size: 60, grid: { show: false } }] : []);
  charts.stroke = timeChart($("chart-stroke"), "peak stroke (%)",
    [{ label: "tweeter (%)", stroke: TWEETER, width: 1.5, value: (u, v) => fmt(v, 2) },
     { label: "woofer (%)", stroke: WOOFER, width: 1.5, value: (u, v) => fmt(v, 2) }]);
  charts.clipped = timeChart($("chart-clipped"), "actuators clipped",
    [{ label: "tweeter", stroke: TWEETER, width: 1.5 }, { label: "woofer", stroke: WOOFER, width: 1.5 }]);
  charts.frames = timeChart($("chart-frames"), "frames (cumulative)",
    [{ label: "rejected", stroke: "#ff6b6b", width: 1.5 },
     { label: info.mode === "live" ? "not seen by the display" : "missing from the file", stroke: "#e8a33d", width: 1.5 }]);
  charts.psd = psdChart($("chart-psd"));
}

function updateCharts(u) {
  const s = u.series, t = s.time_s;
  const rms = info.residual_known ? [t, s.residual_rms_nm, s.slope_rms_urad] : [t, s.slope_rms_urad];
  charts.rms.setData(rms);
  charts.stroke.setData([t, s.tweeter_peak_pct, s.woofer_peak_pct]);
  charts.clipped.setData([t, s.tweeter_clipped, s.woofer_clipped]);
  charts.frames.setData([t, s.rejected, s.missing]);
  if (u.psd) {
    const pos = (v) => v.map((x) => (x > 0 ? x : null));
    charts.psd.setData([u.psd.frequency_hz, pos(u.psd.woofer_nm2_hz), pos(u.psd.tweeter_nm2_hz)]);
    $("psd-caption").textContent =
      `temporal PSD over the last ${u.psd.frames} frames, summed over ${info.geometry.shared_modes} modes; ` +
      `woofer ${fmt(100 * u.psd.woofer_share, 1)} % of their variance`;
  } else {
    $("psd-caption").textContent = "(needs 64 frames)";
  }
}

// ---------- state ----------

function showState(u) {
  const g = info.geometry, st = u.status, s = u.sample;
  $("frame").textContent = String(s.frame);
  $("index").textContent = info.mode === "replay" ? `row ${u.index} of ${u.length}` : `${u.totals.frames} seen`;
  const gains = st ? st.gains : g.gains;
  $("gain").textContent = fmt(gains.gain, 3);
  $("gain-woofer").textContent = fmt(gains.gain_woofer, 3);
  const pm = gains.per_mode;
  $("per-mode-row").hidden = !pm;
  if (pm) {
    $("per-mode").textContent =
      `tweeter ${fmt(pm[0], 3)}–${fmt(pm[1], 3)}, woofer ${fmt(pm[2], 3)}–${fmt(pm[3], 3)}`;
  }
  $("leak").textContent = fmt(gains.leak, 4);
  $("leak-woofer").textContent = fmt(gains.leak_woofer, 4);
  $("alpha").textContent = fmt(gains.alpha, 3);
  $("beta").textContent = fmt(g.beta, 3);
  const rate = info.mode === "live" ? u.totals.rate_hz : g.rate_hz;
  $("rate").textContent = fmt(rate, 1);
  $("residual").textContent = fmt(s.residual_rms_nm, 2);
  $("slope-rms").textContent = fmt(s.slope_rms_urad, 3);
  $("tweeter-peak").textContent = fmt(100 * s.tweeter_peak, 2);
  $("woofer-peak").textContent = fmt(100 * s.woofer_peak, 2);
  $("tweeter-clipped").textContent = String(s.tweeter_clipped);
  $("woofer-clipped").textContent = String(s.woofer_clipped);
  $("tweeter-stroke").textContent = fmt(g.tweeter.stroke_um, 2);
  $("woofer-stroke").textContent = fmt(g.woofer.stroke_um, 2);
  const state = $("loop-state");
  if (info.mode === "live") {
    if (st) {
      state.textContent = (st.closed ? "closed" : "open") + (st.guard ? ` (${st.guard})` : "");
      state.className = st.closed ? "closed" : "open";
      const l = st.latency;
      $("latency").textContent = `p50 ${fmt(l.p50_us, 1)} · p99 ${fmt(l.p99_us, 1)} · max ${fmt(l.max_us, 0)} µs`;
      $("missed").textContent = String(st.missed);
      $("rejected").textContent = String(st.rejected);
      $("loop-frames").textContent = String(st.frames);
      $("health").textContent = "";
    } else {
      state.textContent = "no status";
      state.className = "open";
      $("health").textContent = u.status_error || "";
    }
    $("display-drops").textContent = u.display_overflow ? `(${u.display_overflow} frames dropped)` : "";
  } else {
    state.textContent = s.rejected ? "frame rejected (mirrors held)" : "replay";
    state.className = "";
    $("latency").textContent = s.latency_us !== null && isFinite(s.latency_us)
      ? `${fmt(s.latency_us, 1)} µs (this frame)` : "– (not in the file)";
    $("missed").textContent = String(u.totals.missing);
    $("rejected").textContent = String(u.totals.rejected);
    $("loop-frames").textContent = String(u.totals.frames);
  }
  $("slopes-caption").textContent = `frame ${s.frame}, µrad`;
}

function render(u) {
  showState(u);
  drawSlopes(u);
  drawMirror("tweeter", info.geometry.tweeter, u.tweeter);
  drawMirror("woofer", info.geometry.woofer, u.woofer);
  updateCharts(u);
  const now = performance.now();
  renders.push(now);
  while (renders.length && renders[0] < now - 1000) renders.shift();
  $("updates-per-s").textContent = String(renders.length);
  document.body.dataset.rendered = String(u.sample.frame);
}

// ---------- the loop ----------

async function tick() {
  const start = performance.now();
  try {
    let url = "/api/update";
    if (info.mode === "replay") {
      if (playing) {
        index = Math.min(index + Number($("speed").value), info.frames - 1);
        if (index === info.frames - 1) setPlaying(false);
      }
      $("slider").value = String(index);
      url += `?index=${index}`;
    }
    const r = await api(url, { cache: "no-store" });
    const body = await r.json();
    if (!r.ok) {
      $("health").textContent = body.error || `HTTP ${r.status}`;
    } else {
      $("health").textContent = "";
      render(body);
    }
  } catch (e) {
    $("health").textContent = `server unreachable: ${e}`;
  }
  const wait = info.mode === "replay" && !playing ? 200 : Math.max(0, PERIOD_MS - (performance.now() - start));
  setTimeout(tick, wait);
}

function setPlaying(p) {
  playing = p;
  $("btn-play").textContent = p ? "Pause" : "Play";
}

// A request that acts on the loop takes two POSTs: the server answers the first with its
// question and a single-use nonce; the operator confirms; the second carries the nonce.
async function ctl(request) {
  const msg = $("ctl-message");
  const post = (body) => api("/api/ctl", {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
  });
  try {
    let r = await post(request);
    let body = await r.json();
    if (r.ok && body.nonce) {
      if (!window.confirm(body.question)) return;
      msg.className = ""; msg.textContent = "asking the loop…";
      r = await post({ ...request, confirm: body.nonce });
      body = await r.json();
    }
    if (r.ok && body.ok) {
      msg.className = "ok"; msg.textContent = body.message;
    } else {
      const why = body.message || body.error || `HTTP ${r.status}`;
      msg.className = "refused"; msg.textContent = why.startsWith("refused") ? why : "refused: " + why;
    }
  } catch (e) {
    msg.className = "refused"; msg.textContent = `no answer: ${e}`;
  }
}

function wire() {
  if (info.mode === "live") {
    $("controls-live").hidden = false;
    $("btn-open").onclick = () => ctl({ cmd: "open" });
    $("btn-close").onclick = () => ctl({ cmd: "close" });
    $("btn-zero").onclick = () => ctl({ cmd: "zero" });
    $("btn-gain").onclick = () => {
      const g = Number($("gain-input").value), w = $("gain-woofer-input").value;
      ctl({ cmd: "gain", tweeter: g, woofer: w === "" ? null : Number(w) });
    };
  } else {
    $("controls-replay").hidden = false;
    const slider = $("slider");
    slider.max = String(info.frames - 1);
    slider.oninput = () => { index = Number(slider.value); setPlaying(false); };
    $("btn-play").onclick = () => {
      if (!playing && index >= info.frames - 1) index = 0;
      setPlaying(!playing);
    };
    if (params.has("index")) {
      index = Math.max(0, Math.min(info.frames - 1, Number(params.get("index")) || 0));
      setPlaying(false);
    }
  }
}

async function main() {
  const r = await api("/api/info");
  info = await r.json();
  $("source").textContent = (info.mode === "replay" ? "replay of " : "live: ") + info.source +
    ` · design ${info.design}`;
  document.title = `wtao display · ${info.mode}`;
  wire();
  makeCharts();
  window.addEventListener("resize", () => {
    for (const c of Object.values(charts)) c.setSize({ width: widthOf(c.root.parentElement), height: c.height });
  });
  tick();
}

main();
