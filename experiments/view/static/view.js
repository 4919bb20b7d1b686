// zenform view: draws a run from the frames of experiments/view/server.py on one canvas.
// Frames are binary (see experiments/view/frames.py): a JSON header, then typed arrays.
// The page exposes what it drew on window.zenformView and on <body data-frames data-robots>
// so that a test (or a curious user) can read it.

const STAGE1 = "#a0bcd8"; // not counted yet
const STAGE1_COUNTED = "#4e79a7";
const ROW_COLOURS = ["#f28e2b", "#59a14f", "#e15759", "#b07aa1", "#9c755f", "#edc948",
  "#76b7b2", "#ff9da7", "#bab0ac"];
const DOWN = "#bbbbbb";
const STATUS_DOWN = 1, STATUS_PAUSED = 2, STATUS_PARTITIONED = 4, STATUS_FAILSAFE = 8;
const FLAG_ANCHOR = 2;
const TYPED = { f4: Float32Array, u1: Uint8Array, u2: Uint16Array, u4: Uint32Array };
const VIEW_EASE = 0.12; // how fast the view follows the swarm (fraction per drawn frame)
const FPS_WINDOW_MS = 2000;
const ROBOT_REFRESH_MS = 250;

const $ = (id) => document.getElementById(id);
const canvas = $("swarm");
const ctx = canvas.getContext("2d");
const timeline = $("timeline");
const tctx = timeline.getContext("2d");

const S = {
  info: null,
  timeline: null,
  status: null,
  frame: null, // {t, k, n, counters, x, y, status, lost, lattice}
  vars: {}, // the latest coordination variables (they come only when they change)
  playing: false,
  speed: 1,
  playT: 0,
  askedT: null,
  pending: false,
  seeking: true,
  dirty: true,
  box: null, // the world rectangle shown: {x0, y0, x1, y1}
  selected: null,
  robotInfo: null,
  robotAskedAt: 0,
  hover: null,
  ws: null,
  lastRaf: null,
  live: false,
  events: [],
};

// What a test reads: counters of what was received and drawn.
const stats = {
  framesReceived: 0,
  bytesReceived: 0,
  framesDrawn: 0, // frames drawn, each a new one from the server
  repaints: 0, // every repaint of the canvas
  robotsDrawn: 0,
  draws: [],
  t: null,
  state: "connecting",
  counters: {},
  fps() {
    const now = performance.now();
    this.draws = this.draws.filter((d) => now - d < FPS_WINDOW_MS);
    return this.draws.length / (FPS_WINDOW_MS / 1000);
  },
};
// Where robot i is drawn, in the page's coordinates (for a test's clicks), or null.
stats.robotAt = (i) => {
  const f = S.frame, T = S.transform;
  if (!f || !T || i >= f.n) return null;
  const rect = canvas.getBoundingClientRect();
  return [rect.left + T.sx(f.x[i]), rect.top + T.sy(f.y[i])];
};
window.zenformView = stats;

// ------------------------------------------------------------------ connection

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  S.ws = ws;
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onJson(JSON.parse(ev.data));
    else onFrame(ev.data);
  };
  ws.onopen = () => { banner(null); };
  ws.onclose = () => {
    S.pending = false;
    stats.state = "disconnected";
    banner("disconnected from the view server; retrying…");
    setTimeout(connect, 2000);
  };
}

function send(obj) {
  if (S.ws && S.ws.readyState === WebSocket.OPEN) { S.ws.send(JSON.stringify(obj)); return true; }
  return false;
}

function onJson(msg) {
  if (msg.type === "info") {
    S.info = msg;
    S.live = msg.source === "live";
    S.seeking = true;
    $("player").hidden = S.live;
    if (msg.n > msg.lattice_every_frame_max_n) {
      $("lattice-note").textContent = S.live ? "(not at this n)" : "(fitted while paused at this n)";
    }
    $("title").textContent = `${msg.name}`;
    const p = msg.params || {};
    $("subtitle").textContent = `${msg.source}${msg.run ? " " + msg.run : ""} · n = ${msg.n} · `
      + `${msg.timing || msg.mode} · seed ${msg.seed} · s1 = ${p.s1}, s2 = ${p.s2}, r = ${p.r}, T = ${p.T} s`
      + ` · ${msg.dir}`;
    renderFaults();
    stats.state = S.live ? "connecting" : "replay";
  } else if (msg.type === "timeline") {
    S.timeline = msg;
    S.events = msg.events || [];
    $("slider").min = msg.t0;
    $("slider").max = msg.t1;
    if (S.askedT === null) S.playT = msg.t0;
    stats.state = msg.state;
    const where = msg.bytes_pending ? ` (${msg.bytes_pending} bytes after byte ${msg.bytes_read} are not a whole record)` : "";
    if (msg.state === "torn") banner(`torn log: showing what was written up to t = ${msg.t1.toFixed(1)} s${where}`);
    else if (msg.state === "corrupt") banner(`the log is corrupt at ${msg.corrupt}; showing up to t = ${msg.t1.toFixed(1)} s`);
    else if (msg.state === "no end record") banner(`the run stopped without its end record; showing up to t = ${msg.t1.toFixed(1)} s`);
    else if (msg.state === "growing") banner("the run is still being written: the timeline grows", "info");
    else banner(null);
    if (msg.steps === 0) banner("the log has no positions yet", "info");
    renderEvents();
    drawTimeline();
    S.dirty = true;
  } else if (msg.type === "status") {
    S.status = msg;
    stats.state = msg.state;
    if (msg.events) { S.events = msg.events; renderEvents(); }
    if (msg.state === "ended") banner(`${msg.message}. Replay: zenform view ${S.info ? S.info.dir : "RUN_DIR"}`, "info");
    else if (msg.state === "error") banner(msg.message);
    else if (msg.state === "connecting") banner("connecting to the run…", "info");
    else banner(null);
  } else if (msg.type === "robot") {
    S.robotInfo = msg;
    renderRobot();
    S.dirty = true;
  } else if (msg.type === "empty") {
    S.pending = false;
    banner(msg.message, "info");
  } else if (msg.type === "error") {
    S.pending = false;
    console.warn("view server:", msg.message);
  }
}

function onFrame(buf) {
  const dv = new DataView(buf);
  const hlen = dv.getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, hlen)));
  let off = 4 + hlen;
  const arrays = {};
  for (const [name, dtype, count] of header.fields) {
    const T = TYPED[dtype];
    arrays[name] = new T(buf, off, count);
    const size = T.BYTES_PER_ELEMENT * count;
    off += size + ((4 - (size % 4)) % 4);
  }
  if (S.frame && S.frame.n !== header.n) S.vars = {};
  for (const name of ["stage", "N", "xi", "K", "psi", "phi", "flags"]) {
    if (arrays[name]) S.vars[name] = arrays[name];
  }
  S.frame = {
    t: header.t, k: header.k, n: header.n, counters: header.counters,
    x: arrays.x, y: arrays.y, status: arrays.status || null,
    lost: arrays.lost || null, lattice: arrays.lattice || null,
  };
  S.pending = false;
  S.dirty = true;
  S.newFrame = true;
  stats.framesReceived += 1;
  stats.bytesReceived += buf.byteLength;
  stats.t = header.t;
  stats.lattice = S.frame.lattice !== null;
  stats.counters = header.counters;
  if (S.live) S.playT = header.t;
  renderCounters();
  if (S.selected !== null && performance.now() - S.robotAskedAt > ROBOT_REFRESH_MS) askRobot();
}

// ------------------------------------------------------------------ panels

function banner(text, kind) {
  const b = $("banner");
  b.hidden = !text;
  b.textContent = text || "";
  b.className = "banner" + (kind ? " " + kind : "");
}

function fmt(v, digits = 0) {
  if (v === null || v === undefined) return "—";
  if (typeof v === "number") return v.toFixed(digits);
  return String(v);
}

function renderCounters() {
  const f = S.frame, c = f.counters;
  const rows = [
    ["t", `${f.t.toFixed(1)} s (k = ${f.k})`],
    ["stage 1 / 2", `${fmt(c.stage1)} / ${fmt(c.stage2)}`],
    ["K̄", fmt(c.K ?? consensusK())],
    ["error", c.error == null ? "—" : `${c.error.toExponential(2)} m${c.formed ? "  formed" : ""}`],
    ["delivered", `${fmt(c.delivered)}  (${fmt(c.delivered_per_s)}/s)`],
    ["dropped", `${fmt(c.dropped)}  (${fmt(c.dropped_per_s)}/s)`],
    ["rejected", `${fmt(c.rejected)}  (${fmt(c.rejected_per_s)}/s)`],
    ["down", fmt(c.down)],
  ];
  $("counters").innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td class="num">${v}</td></tr>`).join("");
  const n = f.n || 1;
  $("stagebar1").style.width = `${100 * (c.stage1 || 0) / n}%`;
  $("stagebar2").style.width = `${100 * (c.stage2 || 0) / n}%`;
  $("clock").textContent = `t = ${f.t.toFixed(1)} s` + (S.timeline ? ` / ${S.timeline.t1.toFixed(1)} s` : "");
  if (!S.live && !S.slidingByHand) $("slider").value = f.t;
  renderRowLegend();
}

function renderRowLegend() {
  const V = S.vars;
  const rows = new Set();
  if (V.stage) for (let i = 0; i < V.stage.length; i++) if (V.stage[i] === 2) rows.add(V.xi[i]);
  const key = [...rows].sort((a, b) => a - b).join(",");
  if (key === S.rowLegend) return;
  S.rowLegend = key;
  const dots = [...rows].sort((a, b) => a - b).slice(0, ROW_COLOURS.length).map((r) =>
    `<i class="dot" style="background:${ROW_COLOURS[(r - 1) % ROW_COLOURS.length]}"></i>${r}`).join(" ");
  $("legend-rows").innerHTML = rows.size ? `stage 2, row ξ: ${dots}` : "stage 2: coloured by row ξ";
}

function consensusK() {
  const K = S.vars.K;
  if (!K || K.length === 0) return null;
  return K.every((v) => v === K[0]) ? K[0] : "no consensus";
}

function renderFaults() {
  const faults = (S.info && S.info.faults) || {};
  const shown = (v) => (typeof v === "object"
    ? Object.entries(v).map(([k, x]) => `${k} = ${x}`).join(", ") : String(v));
  const rows = Object.entries(faults).map(([k, v]) =>
    `<tr><td>${k.replace(/^(faults|clocks|agent)\./, "$1 ")}</td><td class="num">${shown(v)}</td></tr>`);
  $("faults").innerHTML = rows.length ? rows.join("") : "<tr><td>none: a perfect network</td></tr>";
}

function renderEvents() {
  const items = [];
  for (const o of (S.info && S.info.schedule) || []) {
    const until = o.until === null ? "for good" : `until ${o.until.toFixed(1)} s`;
    items.push([o.at, `${o.at.toFixed(1)} s: ${o.kind} robots ${o.robots.join(", ")} ${until} (scheduled)`]);
  }
  for (const [t, robot, change] of S.events) items.push([t, `${t.toFixed(1)} s: robot ${robot} ${change}`]);
  items.sort((a, b) => a[0] - b[0]);
  const now = S.frame ? S.frame.t : 0;
  $("events").innerHTML = items.length
    ? items.map(([t, s]) => `<li class="${t <= now ? "past" : ""}">${s}</li>`).join("")
    : "<li>none</li>";
}

function renderRobot() {
  const r = S.robotInfo;
  $("robot-id").textContent = r ? `${r.id}` : "(click one)";
  if (!r) { $("robot").innerHTML = ""; return; }
  if (r.unknown) { $("robot").innerHTML = "<tr><td>not heard from yet</td></tr>"; return; }
  const deg = (a) => (a === undefined ? "—" : `${a.toFixed(4)} rad (${(a * 180 / Math.PI).toFixed(1)}°)`);
  const shown = (v) => (typeof v === "number" && !Number.isInteger(v) ? v.toFixed(4) : JSON.stringify(v));
  const rows = r.law // another law: its broadcast's own fields, by its schema's names
    ? [...Object.entries(r.law).map(([k, v]) => [k, shown(v)]),
       ["position", `${r.x.toFixed(3)}, ${r.y.toFixed(3)} m`]]
    : [
      ["stage", r.stage], ["N (ID)", r.N === 0 ? "0 (not counted)" : r.N], ["ξ (row)", r.xi],
      ["K", r.K], ["ψ", deg(r.psi)], ["φ", deg(r.phi)],
      ["position", `${r.x.toFixed(3)}, ${r.y.toFixed(3)} m`],
      ["calm / anchor / desc.", `${r.calm ? "yes" : "no"} / ${r.anchor ? "yes" : "no"} / ${r.descending ? "yes" : "no"}`],
    ];
  if (r.late !== undefined) rows.push(["late", `${(r.late * 1000).toFixed(1)} ms`]);
  if (r.failsafe !== undefined) rows.push(["failsafe", r.failsafe ? "yes" : "no"]);
  rows.push(["last heard", r.heard === null ? "not followed at this n" : (r.heard.length ? r.heard.join(", ") : "nobody")]);
  if (r.heard_t !== null && r.heard_t !== undefined) rows.push(["heard at", `${r.heard_t.toFixed(1)} s`]);
  if (r.missed && r.missed.length) rows.push(["lost from", r.missed.join(", ")]);
  $("robot").innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td>${v ?? "—"}</td></tr>`).join("");
}

function askRobot() {
  if (S.selected === null) return;
  S.robotAskedAt = performance.now();
  send({ type: "robot", id: S.selected, t: S.frame ? S.frame.t : 0 });
}

// ------------------------------------------------------------------ drawing

function resize() {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
    S.dirty = true;
  }
  const tw = timeline.clientWidth;
  if (timeline.width !== Math.round(tw * dpr)) {
    timeline.width = Math.round(tw * dpr);
    timeline.height = Math.round(40 * dpr);
    drawTimeline();
  }
}

function targetBox(f) {
  let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
  for (let i = 0; i < f.n; i++) {
    const x = f.x[i], y = f.y[i];
    if (x < x0) x0 = x; if (x > x1) x1 = x; if (y < y0) y0 = y; if (y > y1) y1 = y;
  }
  const margin = Math.max(1.0, 0.08 * Math.max(x1 - x0, y1 - y0));
  return { x0: x0 - margin, y0: y0 - margin, x1: x1 + margin, y1: y1 + margin };
}

function transform(box, w, h) {
  const scale = Math.min(w / (box.x1 - box.x0), h / (box.y1 - box.y0));
  const cx = (box.x0 + box.x1) / 2, cy = (box.y0 + box.y1) / 2;
  return { scale, sx: (x) => w / 2 + (x - cx) * scale, sy: (y) => h / 2 - (y - cy) * scale };
}

function draw() {
  const f = S.frame;
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.width / dpr, h = canvas.height / dpr;
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, w, h);
  if (!f || !f.n) return false;
  const target = targetBox(f);
  if (!S.box || S.seeking) S.box = target;
  else {
    let moving = false;
    for (const key of ["x0", "y0", "x1", "y1"]) {
      const d = target[key] - S.box[key];
      if (Math.abs(d) > 1e-3) { S.box[key] += VIEW_EASE * d; moving = true; }
    }
    if (moving) S.dirty = true; // keep easing on the next animation frame
  }
  S.seeking = false;
  const T = transform(S.box, w, h);
  const { sx, sy, scale } = T;
  const p = (S.info && S.info.params) || {};
  const radius = Math.max(2.5, Math.min(14, 0.22 * (p.s1 || 1) * scale));
  const n = f.n, X = f.x, Y = f.y, V = S.vars, st = f.status;

  drawScale(T, w, h);
  if ($("show-links").checked && p.r) drawLinks(f, T, p.r);
  if ($("show-lattice").checked && f.lattice) {
    ctx.strokeStyle = "rgba(80,80,80,.55)";
    ctx.lineWidth = 1;
    const L = f.lattice, a = Math.max(2, radius * 0.6);
    ctx.beginPath();
    for (let i = 0; i < L.length / 2; i++) {
      const x = sx(L[2 * i]), y = sy(L[2 * i + 1]);
      ctx.rect(x - a, y - a, 2 * a, 2 * a);
      if (n <= S.info.lattice_every_frame_max_n) { ctx.moveTo(x, y); ctx.lineTo(sx(X[i]), sy(Y[i])); }
    }
    ctx.stroke();
  }
  if ($("show-lost").checked && f.lost && f.lost.length) {
    ctx.strokeStyle = "rgba(214,39,40,.75)";
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    for (let j = 0; j < f.lost.length; j += 2) {
      const a = f.lost[j], b = f.lost[j + 1];
      if (a >= n || b >= n) continue;
      ctx.moveTo(sx(X[a]), sy(Y[a])); ctx.lineTo(sx(X[b]), sy(Y[b]));
    }
    ctx.stroke();
  }
  drawSelection(f, T);

  // One path per fill colour: a thousand robots are a handful of fills.
  const groups = new Map();
  for (let i = 0; i < n; i++) {
    let colour;
    if (st && st[i] & STATUS_DOWN) colour = DOWN;
    else if (V.stage && V.stage[i] === 2) colour = ROW_COLOURS[(V.xi[i] - 1) % ROW_COLOURS.length];
    else colour = V.N && V.N[i] > 0 ? STAGE1_COUNTED : STAGE1;
    if (!groups.has(colour)) groups.set(colour, []);
    groups.get(colour).push(i);
  }
  ctx.lineWidth = 1;
  ctx.strokeStyle = "rgba(0,0,0,.55)";
  for (const [colour, ids] of groups) {
    ctx.fillStyle = colour;
    ctx.beginPath();
    for (const i of ids) {
      const x = sx(X[i]), y = sy(Y[i]);
      if (V.flags && V.flags[i] & FLAG_ANCHOR) { // an anchor is a diamond
        ctx.moveTo(x, y - radius * 1.25); ctx.lineTo(x + radius * 1.25, y);
        ctx.lineTo(x, y + radius * 1.25); ctx.lineTo(x - radius * 1.25, y); ctx.closePath();
      } else {
        ctx.moveTo(x + radius, y); ctx.arc(x, y, radius, 0, 2 * Math.PI);
      }
    }
    ctx.fill();
    ctx.stroke();
  }
  if ($("show-heading").checked && V.psi && radius >= 4) {
    ctx.strokeStyle = "rgba(0,0,0,.7)";
    ctx.lineWidth = 1.2;
    ctx.beginPath();
    for (let i = 0; i < n; i++) {
      const x = sx(X[i]), y = sy(Y[i]);
      ctx.moveTo(x, y);
      ctx.lineTo(x + Math.cos(V.psi[i]) * radius * 1.9, y - Math.sin(V.psi[i]) * radius * 1.9);
    }
    ctx.stroke();
  }
  if (st) drawStatusRings(f, T, radius);
  if ($("show-labels").checked && V.N && radius >= 6) {
    ctx.font = `bold ${Math.round(Math.min(13, radius * 1.15))}px system-ui, sans-serif`;
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillStyle = "#fff";
    for (let i = 0; i < n; i++) {
      if (V.N[i] > 0) ctx.fillText(String(V.N[i]), sx(X[i]), sy(Y[i]) + 0.5);
    }
  }
  if (S.hover !== null && S.hover < n) {
    ctx.strokeStyle = "#000"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(sx(X[S.hover]), sy(Y[S.hover]), radius + 3, 0, 2 * Math.PI); ctx.stroke();
  }
  S.transform = T;
  S.radius = radius;
  return true;
}

function drawLinks(f, T, r) {
  // A grid of r-sized cells: each robot looks at its own cell and the next ones only.
  const n = f.n, X = f.x, Y = f.y, cells = new Map();
  const key = (cx, cy) => cx * 73856093 ^ cy * 19349663;
  for (let i = 0; i < n; i++) {
    const k = key(Math.floor(X[i] / r), Math.floor(Y[i] / r));
    if (!cells.has(k)) cells.set(k, []);
    cells.get(k).push(i);
  }
  const r2 = r * r;
  ctx.strokeStyle = "rgba(120,120,120,.22)";
  ctx.lineWidth = 1;
  ctx.beginPath();
  const st = f.status;
  for (let i = 0; i < n; i++) {
    if (st && st[i] & STATUS_DOWN) continue;
    const cx = Math.floor(X[i] / r), cy = Math.floor(Y[i] / r);
    for (let dx = -1; dx <= 1; dx++) for (let dy = -1; dy <= 1; dy++) {
      const ids = cells.get(key(cx + dx, cy + dy));
      if (!ids) continue;
      for (const j of ids) {
        if (j <= i || (st && st[j] & STATUS_DOWN)) continue;
        const ex = X[j] - X[i], ey = Y[j] - Y[i];
        if (ex * ex + ey * ey < r2) { ctx.moveTo(T.sx(X[i]), T.sy(Y[i])); ctx.lineTo(T.sx(X[j]), T.sy(Y[j])); }
      }
    }
  }
  ctx.stroke();
}

function drawStatusRings(f, T, radius) {
  const st = f.status;
  const styles = [
    [STATUS_PAUSED, "#7b3fa0", []],
    [STATUS_PARTITIONED, "#d6339b", [3, 2]],
    [STATUS_FAILSAFE, "#d62728", []],
  ];
  ctx.lineWidth = 2.2;
  for (const [bit, colour, dash] of styles) {
    ctx.strokeStyle = colour;
    ctx.setLineDash(dash);
    ctx.beginPath();
    for (let i = 0; i < f.n; i++) {
      if (!(st[i] & bit)) continue;
      const x = T.sx(f.x[i]), y = T.sy(f.y[i]);
      ctx.moveTo(x + radius + 3, y); ctx.arc(x, y, radius + 3, 0, 2 * Math.PI);
    }
    ctx.stroke();
  }
  ctx.setLineDash([]);
  ctx.strokeStyle = "#555";
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  for (let i = 0; i < f.n; i++) { // a cross over a robot that is down
    if (!(st[i] & STATUS_DOWN)) continue;
    const x = T.sx(f.x[i]), y = T.sy(f.y[i]), a = radius * 0.8;
    ctx.moveTo(x - a, y - a); ctx.lineTo(x + a, y + a); ctx.moveTo(x + a, y - a); ctx.lineTo(x - a, y + a);
  }
  ctx.stroke();
}

function drawSelection(f, T) {
  const r = S.robotInfo;
  if (S.selected === null || !r || r.id !== S.selected || S.selected >= f.n) return;
  const x = T.sx(f.x[S.selected]), y = T.sy(f.y[S.selected]);
  ctx.lineWidth = 2.5;
  for (const [list, colour] of [[r.heard || [], "rgba(44,160,44,.8)"], [r.missed || [], "rgba(214,39,40,.9)"]]) {
    ctx.strokeStyle = colour;
    ctx.beginPath();
    for (const j of list) {
      if (j >= f.n) continue;
      ctx.moveTo(x, y); ctx.lineTo(T.sx(f.x[j]), T.sy(f.y[j]));
    }
    ctx.stroke();
  }
  ctx.strokeStyle = "#000";
  ctx.lineWidth = 2.5;
  ctx.beginPath(); ctx.arc(x, y, (S.radius || 6) + 5, 0, 2 * Math.PI); ctx.stroke();
}

function drawScale(T, w, h) {
  const metres = [0.5, 1, 2, 5, 10, 20, 50, 100].find((m) => m * T.scale >= 60) || 100;
  const px = metres * T.scale;
  ctx.strokeStyle = "#444"; ctx.fillStyle = "#444"; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(w - 20 - px, 20); ctx.lineTo(w - 20, 20); ctx.stroke();
  ctx.font = "12px system-ui, sans-serif"; ctx.textAlign = "center"; ctx.textBaseline = "bottom";
  ctx.fillText(`${metres} m`, w - 20 - px / 2, 17);
}

function drawTimeline() {
  const tl = S.timeline;
  const dpr = window.devicePixelRatio || 1;
  const w = timeline.width / dpr, h = timeline.height / dpr;
  tctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  tctx.clearRect(0, 0, w, h);
  if (!tl || tl.t1 <= tl.t0) return;
  const tx = (t) => ((t - tl.t0) / (tl.t1 - tl.t0)) * w;
  for (const o of (S.info && S.info.schedule) || []) { // scheduled outages: bands
    tctx.fillStyle = o.kind === "partition" ? "rgba(214,51,155,.18)" : o.kind === "pause" ? "rgba(123,63,160,.18)" : "rgba(214,39,40,.18)";
    tctx.fillRect(tx(o.at), 0, Math.max(2, tx(o.until ?? tl.t1) - tx(o.at)), h);
  }
  const m = tl.metrics.filter((e) => e[1] !== null && e[1] > 0);
  if (m.length) { // the formation error, log scale
    const lo = Math.log10(Math.min(...m.map((e) => e[1]))), hi = Math.log10(Math.max(...m.map((e) => e[1])));
    const ty = (e) => h - 3 - ((Math.log10(e) - lo) / Math.max(1e-9, hi - lo)) * (h - 8);
    for (const e of m) if (e[2]) { tctx.fillStyle = "rgba(89,161,79,.25)"; tctx.fillRect(tx(e[0]) - 1, 0, 3, h); }
    tctx.strokeStyle = "#333"; tctx.lineWidth = 1.2;
    tctx.beginPath();
    m.forEach((e, i) => (i ? tctx.lineTo(tx(e[0]), ty(e[1])) : tctx.moveTo(tx(e[0]), ty(e[1]))));
    tctx.stroke();
    tctx.fillStyle = "#777"; tctx.font = "10px system-ui, sans-serif"; tctx.textBaseline = "top";
    tctx.textAlign = "right";
    tctx.fillText("formation error (log scale); green: formed", w - 4, 1);
  }
  for (const [t, , change] of S.events) { // what the nemesis did: ticks
    tctx.strokeStyle = change === "down" ? "#d62728" : change === "pause" ? "#7b3fa0" : "#2ca02c";
    tctx.lineWidth = 2;
    tctx.beginPath(); tctx.moveTo(tx(t), 0); tctx.lineTo(tx(t), h); tctx.stroke();
  }
}

// ------------------------------------------------------------------ playback

function tick(now) {
  const dt = S.lastRaf === null ? 0 : (now - S.lastRaf) / 1000;
  S.lastRaf = now;
  resize();
  if (!S.live && S.timeline) {
    if (S.playing) {
      S.playT += dt * S.speed;
      if (S.playT >= S.timeline.t1) {
        S.playT = S.timeline.t1;
        if (S.timeline.state !== "growing") setPlaying(false);
      }
    }
    // A large swarm's lattice takes seconds to fit: asked for only while paused.
    const lattice = $("show-lattice").checked
      && (!S.playing || S.info.n <= S.info.lattice_every_frame_max_n);
    if (!S.pending && S.playT !== S.askedT) {
      if (send({ type: "frame", t: S.playT, lattice })) { S.pending = true; S.askedT = S.playT; }
    }
  }
  if (S.dirty) {
    S.dirty = false;
    if (draw()) {
      stats.repaints += 1;
      stats.robotsDrawn = S.frame.n;
      document.body.dataset.robots = stats.robotsDrawn;
      if (S.newFrame) { // repaints of the same frame (the view easing) are not counted here
        S.newFrame = false;
        stats.framesDrawn += 1;
        stats.draws.push(now);
        document.body.dataset.frames = stats.framesDrawn;
      }
    }
  }
  requestAnimationFrame(tick);
}

function setPlaying(on) {
  S.playing = on;
  S.askedT = null; // ask again: with the lattice, if it is only fitted while paused
  $("play").textContent = on ? "❚❚" : "▶";
  if (on && S.timeline && S.playT >= S.timeline.t1 && S.timeline.state !== "growing") S.playT = S.timeline.t0;
}

$("play").onclick = () => setPlaying(!S.playing);
$("speed").onchange = (e) => { S.speed = parseFloat(e.target.value); };
$("slider").addEventListener("input", (e) => {
  S.slidingByHand = true;
  S.playT = parseFloat(e.target.value);
  S.seeking = true;
});
$("slider").addEventListener("change", () => { S.slidingByHand = false; });
for (const id of ["show-links", "show-lost", "show-lattice", "show-heading", "show-labels"]) {
  $(id).onchange = () => { S.dirty = true; S.askedT = null; };
}
document.addEventListener("keydown", (e) => {
  if (e.code === "Space" && e.target.tagName !== "INPUT") { e.preventDefault(); setPlaying(!S.playing); }
});

function nearest(ev) {
  const f = S.frame, T = S.transform;
  if (!f || !T) return null;
  const rect = canvas.getBoundingClientRect();
  const mx = ev.clientX - rect.left, my = ev.clientY - rect.top;
  let best = null, bestD = Math.max(12, (S.radius || 6) + 4) ** 2;
  for (let i = 0; i < f.n; i++) {
    const dx = T.sx(f.x[i]) - mx, dy = T.sy(f.y[i]) - my, d = dx * dx + dy * dy;
    if (d < bestD) { bestD = d; best = i; }
  }
  return { id: best, mx, my };
}

canvas.addEventListener("mousemove", (ev) => {
  const hit = nearest(ev);
  const tip = $("tooltip");
  const id = hit ? hit.id : null;
  if (id !== S.hover) { S.hover = id; S.dirty = true; }
  if (id === null) { tip.hidden = true; return; }
  const V = S.vars, st = S.frame.status ? S.frame.status[id] : 0;
  const flags = [st & STATUS_DOWN && "down", st & STATUS_PAUSED && "paused",
    st & STATUS_PARTITIONED && "partitioned", st & STATUS_FAILSAFE && "failsafe"].filter(Boolean);
  tip.textContent = `robot ${id}` + (V.stage ? `\nstage ${V.stage[id]}  N ${V.N[id]}  ξ ${V.xi[id]}  K ${V.K[id]}` : "")
    + (flags.length ? `\n${flags.join(", ")}` : "") + "\nclick for its variables";
  tip.style.left = `${hit.mx + 14}px`;
  tip.style.top = `${hit.my + 10}px`;
  tip.hidden = false;
});
canvas.addEventListener("mouseleave", () => { $("tooltip").hidden = true; S.hover = null; S.dirty = true; });
canvas.addEventListener("click", (ev) => {
  const hit = nearest(ev);
  S.selected = hit ? hit.id : null;
  S.robotInfo = null;
  renderRobot();
  askRobot();
  S.dirty = true;
});
window.addEventListener("resize", () => { S.dirty = true; });

connect();
requestAnimationFrame(tick);
