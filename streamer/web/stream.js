// streamer preview page: the stream's reader, a Worker of the page (preview.js). It holds the WebSocket, parses
// every message and counts every frame as it arrives (received, the numbers missing, the arrival rate, latency),
// off the page's main thread: drawing three faces through a software rasteriser holds that thread for tens of
// milliseconds a frame, and a stream read there waits as long, arrives late and backs up into the daemon's queue.
// The page gets the newest frame whenever it is ready for one (frames that arrive meanwhile are counted, not
// queued), and every other message (hello, basis, warp, state, status, error, ack) in order, the basis and warp
// arrays already typed. The messages' layout is documented in streamer/formats/wire.py.
"use strict";

const MISSED_KEPT = 1000;        // missing frame numbers kept (the count goes on)
let address = null, socket = null;
let newest = null, pageReady = true;
const counts = { received: 0, gaps: 0, missed: [], missedSent: 0, lastNumber: null };
const arrivals = [], daemonMs = [], transportMs = [];

onmessage = (event) => {
  const m = event.data;
  if (m.type === "connect") { address = m.address; connect(); }
  else if (m.type === "send") {
    if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify(m.message));
  } else if (m.type === "ready") { pageReady = true; handOver(); }
};

function median(values) {
  if (!values.length) return null;
  const s = values.slice().sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

// What the page shows of the stream: counts since the page opened, rates over the last second.
function stats() {
  const now = performance.now();
  while (arrivals.length && arrivals[0] < now - 1000) { arrivals.shift(); daemonMs.shift(); transportMs.shift(); }
  const missed = counts.missed.slice(counts.missedSent);
  counts.missedSent = counts.missed.length;
  return { received: counts.received, last: counts.lastNumber, gaps: counts.gaps, missed, fps: arrivals.length,
           daemonMs: median(daemonMs), transportMs: median(transportMs) };
}

function handOver() {
  if (!pageReady || !newest) return;
  pageReady = false;
  postMessage({ type: "frame", frame: newest, stats: stats() });
  newest = null;
}

function onFrame(f) {
  const now = performance.now();
  counts.received += 1;
  if (counts.lastNumber !== null && f.n > counts.lastNumber + 1) {
    counts.gaps += f.n - counts.lastNumber - 1;
    for (let n = counts.lastNumber + 1; n < f.n && counts.missed.length < MISSED_KEPT; n++) counts.missed.push(n);
  }
  counts.lastNumber = f.n;
  arrivals.push(now);
  daemonMs.push(f.end_to_end_ms);
  transportMs.push(Date.now() - f.sent * 1000);
  newest = f;
  handOver();
}

function connect() {
  socket = new WebSocket(address);
  socket.onopen = () => postMessage({ type: "open" });
  socket.onclose = () => {
    postMessage({ type: "closed" });
    setTimeout(connect, 1000);
  };
  socket.onmessage = (event) => {
    let m;
    try { m = JSON.parse(event.data); } catch (error) { postMessage({ type: "unreadable", problem: String(error) }); return; }
    if (m.type === "frame") { onFrame(m); return; }
    // One channel's displacement per unit contraction, one marker's column of the warp: typed here, and their
    // buffers handed to the page (moved, not copied).
    if (m.type === "basis" && Array.isArray(m.index)) {
      m.index = Uint32Array.from(m.index); m.delta = Float32Array.from(m.delta);
      postMessage(m, [m.index.buffer, m.delta.buffer]);
    } else if (m.type === "warp" && Array.isArray(m.index)) {
      m.index = Uint32Array.from(m.index); m.weight = Float32Array.from(m.weight);
      postMessage(m, [m.index.buffer, m.weight.buffer]);
    } else {
      postMessage(m);
    }
  };
}

// The counts go to the page every quarter second even when no frame comes (the HUD shows the stream stopping).
setInterval(() => postMessage({ type: "stats", stats: stats() }), 250);
