// WebSocket clients of the viewer that behave like pages without drawing (they read and parse
// every message), and optionally one that connects and never reads: the load side of
// scripts/bench-viewer.sh.
//
//   node clients.mjs --url ws://127.0.0.1:8080/ws --clients N [--frozen] --seconds S
//
// Prints one JSON object: per client, messages, bytes, chunks and how it ended.
import WebSocket from 'ws';

const arg = (name, dflt) => {
  const i = process.argv.indexOf(`--${name}`);
  return i < 0 ? dflt : process.argv[i + 1];
};
const url = arg('url');
const n = Number(arg('clients', '1'));
const seconds = Number(arg('seconds', '30'));
const clients = [];
for (let i = 0; i < n; i++) {
  // latencies: keyframe capture -> chunk message received, for chunks that changed while watching.
  const c = { messages: 0, bytes: 0, chunks: 0, latencies_ms: [], closed: null };
  const ws = new WebSocket(url);
  ws.binaryType = 'arraybuffer';
  ws.on('message', (data, isBinary) => {
    c.messages++;
    c.bytes += data.byteLength || data.length;
    if (isBinary) {
      const b = Buffer.from(data);
      const h = JSON.parse(b.toString('utf8', 4, 4 + b.readUInt32LE(0)));
      if (h.type === 'chunk') {
        c.chunks++;
        if (!h.snapshot) c.latencies_ms.push(Date.now() - h.t_capture_unix_ns / 1e6);
      }
    } else {
      JSON.parse(data.toString());
    }
  });
  ws.on('close', (code, reason) => { c.closed = `${code} ${reason}`; });
  ws.on('error', (e) => { c.closed = String(e); });
  clients.push(c);
}
let frozen = null;
if (process.argv.includes('--frozen')) {
  frozen = { closed: null };
  const ws = new WebSocket(url);
  ws.on('open', () => ws._socket.pause());
  ws.on('close', (code) => { frozen.closed = String(code); });
  ws.on('error', (e) => { frozen.closed = String(e); });
}
setTimeout(() => {
  console.log(JSON.stringify({ clients, frozen }));
  process.exit(0);
}, seconds * 1000);
