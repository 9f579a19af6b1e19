// streamer preview page: the stream's reader, a Worker of the page (preview.js). It holds the WebSocket, parses
// every message and counts every frame as it arrives (received, the numbers missing, the arrival rate, latency),
// off the page's main thread: drawing three faces through a software rasteriser holds that thread for tens of
// milliseconds a frame, and a stream read there waits as long, arrives late and backs up into the daemon's queue.
// The page gets every message as it is parsed, in order (a frame with the counts so far; the basis and warp
// arrays already typed); its handler for a frame only keeps it as the newest, so the frames that arrive while a
// draw holds the page are taken in at once when it ends and the next draw shows the newest of them. The messages'
// layout is documented in streamer/formats/wire.py.
"use strict";

const MISSED_KEPT = 1000;        // missing frame numbers kept (the count goes on)
let address = null, socket = null;
const counts = { received: 0, gaps: 0, missed: [], missedSent: 0, lastNumber: null };
const arrivals = [], daemonMs = [], transportMs = [];

onmessage = (event) => {
  const m = event.data;
  if (m.type === "connect") { address = m.address; connect(); }
  else if (m.type === "send") {
    if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify(m.message));
  }
};

function median(values) {
  if (!values.length) return null;
  const s = values.slice().sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

// The counts since the page opened (the missing numbers: those not yet sent to the page).
function tally() {
  const missed = counts.missed.slice(counts.missedSent);
  counts.missedSent = counts.missed.length;
  return { received: counts.received, last: counts.lastNumber, gaps: counts.gaps, missed };
}

// ... and the rates and latency over the last second, every quarter second.
function stats() {
  const now = performance.now();
  while (arrivals.length && arrivals[0] < now - 1000) { arrivals.shift(); daemonMs.shift(); transportMs.shift(); }
  return Object.assign(tally(), { fps: arrivals.length, daemonMs: median(daemonMs), transportMs: median(transportMs) });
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
  postMessage({ type: "frame", frame: f, counts: tally() });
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
    try {
      m = JSON.parse(event.data);
    } catch (error) {
      postMessage({ type: "unreadable", problem: String(error) });
      return;
    }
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
