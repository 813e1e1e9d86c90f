// The live view's page: a WebSocket client of gateway/outputs/view.py drawing every stream as
// a 3D skeleton (three.js, vendored), its loss figures, events and the finished sessions.
import * as THREE from 'three';  // vendor/three/three.bundle.min.js (exports.js lists it)
import { OrbitControls } from 'three';

const POSE = 1, CLIP = 2;
const MARK_COLOURS = [new THREE.Color(0xd8dde3), new THREE.Color(0xf2b233),
                      new THREE.Color(0xef4b4b)];
const STREAM_COLOURS = [0x4fa3ff, 0x6fd37a, 0xc77dff, 0xffa552, 0x3fd0c9, 0xff6fa8,
                        0xb5c94a, 0x9aa7ff];
const SPACING_CM = 220;   // live streams side by side along x
const $ = (id) => document.getElementById(id);

// Figures the benchmark and the tests read (never written by them).
// Page-load marks (ms since navigation start): module started / done, socket open, first
// skeleton message, first pose, first frame drawn with a pose; view: the decoder's counters.
const status = window.liveview = { opened: performance.now(), moduleDoneAt: null,
                                   socketOpenAt: null, firstSkeletonAt: null, firstPoseAt: null,
                                   firstRenderAt: null, poses: 0, renders: 0, clipFrame: null,
                                   errors: [], view: null, closes: [] };

// ------------------------------------------------------------------ the scene
const canvas = $('canvas');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x15181d);
const camera = new THREE.PerspectiveCamera(45, 1, 1, 20000);
camera.position.set(250, 220, 420);
const controls = new OrbitControls(camera, canvas);
controls.target.set(0, 90, 0);
controls.update();
// Drawn only when something changed (a pose, the camera, playback): software GL is costly.
// The first frame waits (up to FIRST_DRAW_WAIT_MS) for the first pose: drawing the empty scene
// first would make the first skeleton wait for a whole software-GL frame.
let dirty = true;
const FIRST_DRAW_WAIT_MS = 1000;
const firstDrawBy = performance.now() + FIRST_DRAW_WAIT_MS;
controls.addEventListener('change', () => { dirty = true; });
const grid = new THREE.GridHelper(2000, 40, 0x56606c, 0x2f353d);  // 50 cm squares
scene.add(grid);
scene.add(new THREE.AxesHelper(50));
scene.add(new THREE.HemisphereLight(0xffffff, 0x333344, 2.2));

// Until the user moves the camera, it frames every lane placed so far.
let userMoved = false, lanes = 0, tallest = 0, liveFraming = null;
controls.addEventListener('start', () => { userMoved = true; });
function frameAll(lane, height) {
  lanes = Math.max(lanes, lane + 1);
  tallest = Math.max(tallest, height);
  if (userMoved) return;
  const width = (lanes - 1) * SPACING_CM;
  const distance = Math.max(1.9 * tallest, 1.1 * width + tallest);
  controls.target.set(width / 2, tallest / 2, 0);
  camera.position.set(width / 2 + 0.35 * distance, 0.55 * tallest + 0.25 * distance, distance);
  controls.update();
}

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) ||
      canvas.height !== Math.floor(h * renderer.getPixelRatio())) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
    dirty = true;
  }
}

// One skeleton drawn as bones (line segments) and joints (instanced spheres, tinted by mark).
class Figure {
  constructor(parents, colour) {
    this.parents = parents;
    this.group = new THREE.Group();
    const bones = parents.filter((p) => p >= 0).length;
    this.bonePositions = new Float32Array(bones * 6);
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(this.bonePositions, 3));
    this.lines = new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ color: colour }));
    this.lines.frustumCulled = false;
    const sphere = new THREE.SphereGeometry(parents.length > 40 ? 0.9 : 2.4, 10, 8);
    this.joints = new THREE.InstancedMesh(sphere, new THREE.MeshLambertMaterial(),
                                          parents.length);
    this.joints.frustumCulled = false;
    for (let j = 0; j < parents.length; j++) this.joints.setColorAt(j, MARK_COLOURS[0]);
    this.group.add(this.lines, this.joints);
    this.matrix = new THREE.Matrix4();
    this.offset = null;
    scene.add(this.group);
  }
  // positions: Float32Array of J*3 (cm); marks: Uint8Array of J or null
  set(positions, marks) {
    const p = this.parents;
    let k = 0;
    for (let j = 0; j < p.length; j++) {
      if (p[j] < 0) continue;
      for (const src of [p[j], j]) {
        this.bonePositions[k++] = positions[src * 3];
        this.bonePositions[k++] = positions[src * 3 + 1];
        this.bonePositions[k++] = positions[src * 3 + 2];
      }
    }
    this.lines.geometry.attributes.position.needsUpdate = true;
    for (let j = 0; j < p.length; j++) {
      this.matrix.makeTranslation(positions[j * 3], positions[j * 3 + 1], positions[j * 3 + 2]);
      this.joints.setMatrixAt(j, this.matrix);
      if (marks) this.joints.setColorAt(j, MARK_COLOURS[Math.min(marks[j], 2)]);
    }
    this.joints.instanceMatrix.needsUpdate = true;
    if (this.joints.instanceColor) this.joints.instanceColor.needsUpdate = true;
    dirty = true;
  }
  place(index, positions) {  // the first pose puts the figure in its lane, feet on the grid
    if (this.offset) return;
    let minY = Infinity;
    for (let j = 0; j < this.parents.length; j++) minY = Math.min(minY, positions[j * 3 + 1]);
    this.offset = [index * SPACING_CM - positions[0], -Math.min(minY, 0), -positions[2]];
    this.group.position.set(...this.offset);
    let maxY = 0;
    for (let j = 0; j < this.parents.length; j++) maxY = Math.max(maxY, positions[j * 3 + 1]);
    frameAll(index, Math.max(20, maxY - Math.min(minY, 0)));
  }
  dispose() {
    dirty = true;
    scene.remove(this.group);
    this.lines.geometry.dispose();
    this.joints.geometry.dispose();
  }
}

// Forward kinematics of a stream's decoded channels, as gateway/skeleton/kinematics.py does
// it: "Zrotation Xrotation Yrotation" is R = Rz·Rx·Ry on column vectors; a position channel
// replaces that component of the joint's offset; positions in cm (× unit_cm).
function kinematics(info) {
  const J = info.parents.length;
  const plan = [];
  let column = 0;
  for (let j = 0; j < J; j++) {
    const rot = [], pos = [];
    info.channels[j].forEach((name, k) => {
      const axis = 'XYZ'.indexOf(name[0]);
      if (name.endsWith('rotation')) rot.push([axis, column + k]);
      else if (name.endsWith('position')) pos.push([axis, column + k]);
    });
    column += info.channels[j].length;
    plan.push({ rot, pos, parent: info.parents[j], offset: info.offsets[j] });
  }
  const R = new Float64Array(J * 9), P = new Float64Array(J * 3);
  const L = new Float64Array(9), T = new Float64Array(9), t = new Float64Array(3);
  const r = new Float64Array(9);
  const IDENTITY = [1, 0, 0, 0, 1, 0, 0, 0, 1];
  const out = new Float32Array(J * 3);
  const unit = info.unit_cm;
  const DEG = Math.PI / 180;
  function turn(m, axis, degrees) {  // m = m · R_axis(degrees)
    const c = Math.cos(degrees * DEG), s = Math.sin(degrees * DEG);
    const b = (axis + 1) % 3, d = (axis + 2) % 3;
    T.fill(0);
    T[axis * 4] = 1; T[b * 3 + b] = c; T[d * 3 + d] = c; T[b * 3 + d] = -s; T[d * 3 + b] = s;
    for (let i = 0; i < 3; i++) for (let k = 0; k < 3; k++) {
      r[i * 3 + k] = m[i * 3] * T[k] + m[i * 3 + 1] * T[3 + k] + m[i * 3 + 2] * T[6 + k];
    }
    m.set(r);
  }
  return function (c) {
    for (let j = 0; j < J; j++) {
      const p = plan[j];
      L.set(IDENTITY);
      for (const [axis, col] of p.rot) turn(L, axis, c[col]);
      t.set(p.offset);
      for (const [axis, col] of p.pos) t[axis] = c[col];
      const q = p.parent;
      if (q < 0) {
        R.set(L, j * 9);
        P.set(t, j * 3);
      } else {
        for (let i = 0; i < 3; i++) {
          for (let k = 0; k < 3; k++) {
            R[j * 9 + i * 3 + k] = R[q * 9 + i * 3] * L[k] + R[q * 9 + i * 3 + 1] * L[3 + k] +
                                   R[q * 9 + i * 3 + 2] * L[6 + k];
          }
          P[j * 3 + i] = P[q * 3 + i] + R[q * 9 + i * 3] * t[0] + R[q * 9 + i * 3 + 1] * t[1] +
                         R[q * 9 + i * 3 + 2] * t[2];
        }
      }
      for (let i = 0; i < 3; i++) out[j * 3 + i] = P[j * 3 + i] * unit;
    }
    return out;
  };
}

// ------------------------------------------------------------------ state
const streams = new Map();    // stream id -> { info, figure, stats, card }
let sessions = [];
let clip = null;              // { header, positions, frames, joints, figure, frame, playing }
let pendingClip = null;
let requestId = 1;
let lastFrameTime = performance.now();
// Poses come a few frames a message, one message every messageInterval ms (hello); each
// stream's are played out on this page's clock at their frame times (see schedule()).
let messageInterval = 100;
const PLAYOUT_QUEUE = 64;     // poses waiting per stream (a hidden tab draws none)

function hex(id) { return (id >>> 0).toString(16).padStart(8, '0'); }
function fmt(v, digits = 0) { return v === null || v === undefined ? '–' : v.toFixed(digits); }
function pct(v) { return v === null || v === undefined ? '–' : (100 * v).toFixed(1) + ' %'; }

function streamCard(s) {
  const card = document.createElement('div');
  card.className = 'stream';
  card.dataset.stream = hex(s.info.stream);
  const colour = '#' + STREAM_COLOURS[s.lane % STREAM_COLOURS.length].toString(16).padStart(6, '0');
  card.innerHTML = `<header><span><i class="swatch" style="background:${colour}"></i>` +
    `${hex(s.info.stream)}</span><span data-field="state">live</span></header>
    <dl>
      <dt>source</dt><dd class="wide" data-field="source">–</dd>
      <dt>method</dt><dd data-field="method">–</dd>
      <dt>fps</dt><dd data-field="fps">–</dd><dt>delay</dt><dd data-field="delay">–</dd>
      <dt>joints</dt><dd data-field="joints">${s.info.joints.length}</dd>
      <dt title="keyframes whose value came: its whole code (v3: a coarse copy)">received</dt><dd data-counter="received">0</dd>
      <dt title="keyframes decoded that were not received: repaired + interpolated">lost</dt><dd data-counter="lost">0</dd>
      <dt>frames</dt><dd data-counter="frames">0</dd>
      <dt title="lost keyframes rebuilt from repair copies or syndromes with the spline estimate">repaired</dt><dd data-counter="repaired">0</dd>
      <dt title="lost keyframes filled by the spline: nothing usable came">interpolated</dt><dd data-counter="interpolated">0</dd>
      <dt title="datagrams lost, measured">loss</dt><dd data-field="loss">–</dd>
      <dt title="mean burst of lost datagrams">burst</dt><dd data-field="burst">–</dd>
    </dl><canvas class="spark" width="320" height="26" title="datagram loss per second, last 60 s"></canvas>`;
  const list = $('streams');
  list.querySelector('.empty')?.remove();
  list.appendChild(card);
  return card;
}

function onSkeleton(m) {
  if (streams.has(m.stream)) return;
  const lane = streams.size;
  const s = { info: m, lane, figure: new Figure(m.parents, STREAM_COLOURS[lane % 8]),
              positions: kinematics(m), queue: [], base: null, shownDelay: null };
  s.card = streamCard(s);
  streams.set(m.stream, s);
  if (clip) s.figure.group.visible = false;
}

function onStats(m) {
  for (const st of m.streams) {
    const s = streams.get(st.stream);
    if (!s) continue;
    const card = s.card;
    const set = (sel, text) => { const el = card.querySelector(sel); if (el) el.textContent = text; };
    set('[data-field="source"]', st.source || '–');
    set('[data-field="method"]', st.method);
    set('[data-field="fps"]', fmt(st.fps, 1));
    // capture → drawn here (the decoder's delay, its batching and this page's playout), or
    // capture → decoded until a pose is drawn
    const delay = s.shownDelay ?? st.delay_s;
    set('[data-field="delay"]', delay === null ? '–' : `${(1000 * delay).toFixed(0)} ms`);
    set('[data-field="loss"]', pct(st.loss_rate));
    set('[data-field="burst"]', st.mean_burst === null ? '–' : fmt(st.mean_burst, 1));
    set('[data-field="state"]', st.closed ? 'ended' : 'live');
    for (const [k, v] of Object.entries(st.counters)) set(`[data-counter="${k}"]`, String(v));
    card.classList.toggle('closed', st.closed);
    drawSpark(card.querySelector('.spark'), st.loss_history);
  }
  const v = m.view || {};
  if (m.view) status.view = m.view;
  $('viewinfo').textContent = v.clients === undefined ? '' :
    `· ${v.clients} viewer${v.clients === 1 ? '' : 's'}`;
}

function drawSpark(c, values) {
  const g = c.getContext('2d');
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = '#39414b';
  g.strokeRect(0.5, 0.5, c.width - 1, c.height - 1);
  if (!values || !values.length) return;
  const step = c.width / 60;
  g.fillStyle = '#ef4b4b';
  values.forEach((v, i) => {
    if (v === null) return;
    const h = Math.max(1, v * (c.height - 2));
    g.fillRect(c.width - (values.length - i) * step, c.height - 1 - h, Math.max(step - 1, 1), h);
  });
}

function onEvent(m) {
  const li = document.createElement('li');
  li.dataset.event = m.event;
  let text;
  if (m.event === 'gait_match') {
    text = `<span class="kind">gait match</span> <b data-field="subject"></b> score ` +
      `${fmt(m.score, 3)} (${m.score_kind || ''}) at ${fmt(m.time, 2)} s`;
  } else {
    text = `<span class="kind">${m.event.replace('_', ' ')}</span> <b data-field="subject"></b>`;
  }
  li.innerHTML = `${text} <small>${m.received_utc || ''}` +
    `${m.stream !== undefined ? ' · ' + hex(m.stream) : ''}</small>`;
  li.querySelector('[data-field="subject"]').textContent = m.subject || m.clip || m.reason || '';
  const list = $('events');
  list.prepend(li);
  while (list.children.length > 50) list.lastChild.remove();
}

function onSessions(m) {
  sessions = m.files;
  const ul = $('sessions');
  ul.replaceChildren();
  for (const f of sessions) {
    const li = document.createElement('li');
    li.dataset.session = f.bvh;
    const s = f.summary || {};
    const c = s.counters || {};
    li.innerHTML = `<span><span data-field="name"></span><br><span class="meta"></span></span>` +
      `<button type="button">play</button>`;
    li.querySelector('[data-field="name"]').textContent = f.bvh;
    li.querySelector('.meta').textContent = `${s.frames ?? '?'} frames · ${fmt(s.fps, 0)} fps · ` +
      `lost ${c.lost ?? '?'} · repaired ${c.repaired ?? '?'} · ${s.closed ?? ''}`;
    li.querySelector('button').onclick = () => requestPlay(f.bvh);
    ul.appendChild(li);
  }
  if (!sessions.length) ul.innerHTML = '<li class="empty">none yet</li>';
}

function onPoses(buf) {  // records, each padded to 4 bytes; a stream's in frame order
  const v = new DataView(buf);
  const arrived = performance.now();
  let at = 0;
  while (at + 20 <= buf.byteLength && v.getUint8(at) === POSE) {
    const joints = v.getUint16(at + 2, true), id = v.getUint32(at + 4, true);
    const channels = v.getUint16(at + 16, true);
    const size = 20 + channels * 4 + joints + ((4 - joints % 4) % 4);
    if (at + size > buf.byteLength) return;
    const s = streams.get(id);
    if (s && joints === s.info.parents.length) {
      schedule(s, { frame: v.getUint32(at + 8, true), delay: v.getFloat32(at + 12, true),
                    channels: new Float32Array(buf, at + 20, channels),
                    marks: new Uint8Array(buf, at + 20 + channels * 4, joints), arrived });
      status.poses++;
      if (status.firstPoseAt === null) status.firstPoseAt = performance.now();
    }
    at += size;
  }
}

// Frame f of a stream is due at s.base + f · 1000 / fps (ms, this page's clock).  The first
// pose is due at once; a pose that arrives after its time moves the clock so that it is due
// one message interval after its arrival (the frames of a message then spread over the time
// to the next one), and so does one that would wait more than two intervals.
function schedule(s, pose) {
  const step = 1000 / (s.info.fps || 30);
  const last = s.queue.length ? s.queue[s.queue.length - 1].frame : s.shownFrame;
  if (last !== undefined && pose.frame <= last) {  // a restarted stream: start again
    s.queue.length = 0;
    s.base = null;
  }
  const due = s.base === null ? null : s.base + pose.frame * step;
  if (due === null) s.base = pose.arrived - pose.frame * step;
  else if (due < pose.arrived || due > pose.arrived + 2 * messageInterval) {
    s.base = pose.arrived + messageInterval - pose.frame * step;
  }
  s.queue.push(pose);
  if (s.queue.length > PLAYOUT_QUEUE) s.queue.shift();
}

function playDue(now) {  // each stream's newest pose now due becomes the one to draw
  let any = false;
  for (const s of streams.values()) {
    const step = 1000 / (s.info.fps || 30);
    while (s.queue.length && s.base + s.queue[0].frame * step <= now) {
      s.pending = s.queue.shift();
      any = true;
    }
  }
  return any;
}

function showPending(now) {  // each stream's pose due, turned into positions only now
  let shown = 0;
  for (const [id, s] of streams) {
    const p = s.pending;
    if (!p) continue;
    s.pending = null;
    const positions = s.positions(p.channels);
    s.figure.place(s.lane, positions);
    s.figure.set(positions, p.marks);
    s.shownFrame = p.frame;
    s.shownDelay = Number.isNaN(p.delay) ? null : p.delay + (now - p.arrived) / 1000;
    status.lastPose = { stream: id, frame: p.frame, positions: Array.from(positions) };
    shown++;
  }
  return shown;
}

// ------------------------------------------------------------------ playback
function requestPlay(name) {
  pendingClip = { id: requestId++, name };
  send({ type: 'play', file: name, id: pendingClip.id });
}

function onClipHeader(m) { if (pendingClip && m.id === pendingClip.id) pendingClip.header = m; }

function onClipData(buf) {
  const v = new DataView(buf);
  const joints = v.getUint16(2, true), id = v.getUint32(4, true), frames = v.getUint32(8, true);
  if (!pendingClip || pendingClip.id !== id || !pendingClip.header) return;
  if (buf.byteLength < 16 + frames * joints * 12) return;
  if (clip) clip.figure.dispose();
  const header = pendingClip.header;
  pendingClip = null;
  clip = { header, frames, joints, positions: new Float32Array(buf, 16, frames * joints * 3),
           figure: new Figure(header.parents, 0xffffff), frame: 0, playing: true,
           fps: v.getFloat32(12, true) };
  liveFraming = liveFraming || { lanes, tallest };
  lanes = 0;
  tallest = 0;
  clip.figure.place(0, clip.positions.subarray(0, joints * 3));
  for (const s of streams.values()) s.figure.group.visible = false;
  $('player').hidden = false;
  $('scrub').max = String(frames - 1);
  $('clipname').textContent = header.file;
  $('play').textContent = 'pause';
  showClipFrame();
}

function showClipFrame() {
  const i = Math.min(Math.floor(clip.frame), clip.frames - 1);
  const J = clip.joints;
  clip.figure.set(clip.positions.subarray(i * J * 3, (i + 1) * J * 3), null);
  $('scrub').value = String(i);
  $('clock').textContent = `${(i / clip.fps).toFixed(2)} / ${((clip.frames - 1) / clip.fps).toFixed(2)} s`;
  status.clipFrame = i;
}

$('play').onclick = () => {
  if (!clip) return;
  if (!clip.playing && clip.frame >= clip.frames - 1) clip.frame = 0;
  clip.playing = !clip.playing;
  $('play').textContent = clip.playing ? 'pause' : 'play';
};
$('scrub').oninput = () => { if (clip) { clip.frame = Number($('scrub').value); showClipFrame(); } };
$('live').onclick = () => {
  if (clip) clip.figure.dispose();
  clip = null;
  status.clipFrame = null;
  $('player').hidden = true;
  for (const s of streams.values()) s.figure.group.visible = true;
  if (liveFraming) {
    lanes = 0;
    tallest = 0;
    frameAll(liveFraming.lanes - 1, liveFraming.tallest);
    liveFraming = null;
  }
  dirty = true;
};

// ------------------------------------------------------------------ the connection
let ws = null;
function send(message) { if (ws && ws.readyState === 1) ws.send(JSON.stringify(message)); }

function onMessage(data) {
  if (typeof data !== 'string') {
    const kind = new Uint8Array(data, 0, 1)[0];
    if (kind === POSE) onPoses(data); else if (kind === CLIP) onClipData(data);
    return;
  }
  const m = JSON.parse(data);
  if (m.type === 'skeleton' && status.firstSkeletonAt === null) {
    status.firstSkeletonAt = performance.now();
  }
  switch (m.type) {
    case 'hello': messageInterval = 1000 * (m.message_interval_s || 0.1); break;
    case 'skeleton': onSkeleton(m); break;
    case 'stats': onStats(m); break;
    case 'closed': onStats({ streams: [m] }); break;
    case 'event': onEvent(m); break;
    case 'sessions': onSessions(m); break;
    case 'clip': onClipHeader(m); break;
    case 'error': status.errors.push(m); break;
    default: break;
  }
}

// The first socket is index.html's (opened before the modules loaded); its messages so far
// are handled at once, so the first frame drawn already holds the skeletons.  A reconnect
// opens a new one.
function connect(freshTab = false) {
  const early = window.liveviewEarly;
  window.liveviewEarly = null;
  const adopt = early && early.ws.readyState <= 1 && !early.overflowed;
  if (early && !adopt) early.ws.close();
  ws = adopt ? early.ws : window.liveviewSocket(freshTab);
  const state = $('connection');
  const opened = () => {
    state.dataset.state = 'open';
    state.textContent = 'connected';
    if (status.socketOpenAt === null) status.socketOpenAt = performance.now();
  };
  ws.onopen = opened;
  ws.onclose = (e) => {
    state.dataset.state = 'closed';
    state.textContent = `disconnected (${e.code}${e.reason ? ' ' + e.reason : ''}); retrying`;
    status.closes.push(e.code);
    // 4001: another tab took this tab's id (a copied tab's sessionStorage): a new one
    setTimeout(() => connect(e.code === 4001), 2000);
  };
  ws.onmessage = (e) => onMessage(e.data);
  if (adopt) {
    if (ws.readyState === 1) {
      opened();
      status.socketOpenAt = early.openAt ?? status.socketOpenAt;
    }
    for (const data of early.messages) onMessage(data);
  }
}

// ------------------------------------------------------------------ the render loop
function frame(t) {
  resize();
  const dt = (t - lastFrameTime) / 1000;
  lastFrameTime = t;
  if (clip && clip.playing) {
    clip.frame += dt * clip.fps * Number($('speed').value);
    if (clip.frame >= clip.frames - 1) {
      clip.frame = clip.frames - 1;
      clip.playing = false;
      $('play').textContent = 'play';
    }
    showClipFrame();
  }
  controls.update();
  if (playDue(t)) dirty = true;
  if (dirty && (status.renders > 0 || status.firstPoseAt !== null || clip || t >= firstDrawBy)) {
    const shown = showPending(t);
    dirty = false;
    renderer.render(scene, camera);
    status.renders++;
    if (shown && status.firstRenderAt === null) status.firstRenderAt = performance.now();
  }
  requestAnimationFrame(frame);
}

// The shader programs of the scene and of a figure are compiled now, while the socket's first
// messages arrive (in parallel where KHR_parallel_shader_compile is offered), not in the frame
// that draws the first skeleton.  The figure's materials stay alive, and so do the programs.
const warmup = new Figure([-1, 0], 0xffffff);
renderer.compileAsync(scene, camera).catch(() => {}).finally(() => warmup.dispose());
warmup.group.visible = false;  // compileAsync took its programs synchronously: never drawn
status.moduleDoneAt = performance.now();
connect();
requestAnimationFrame(frame);
