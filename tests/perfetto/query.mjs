// Runs SQL queries against a trace with Perfetto's own trace processor (the WebAssembly build
// that ships in Perfetto's UI, engine_bundle.js + trace_processor.wasm), fully offline.
//
//   node query.mjs TRACE.json 'SQL' ['SQL' ...]
//
// Prints one JSON document: {"results": [{"sql", "columns", "rows": [{col: value}], "error"}]}.
// Exits 2 if the trace cannot be loaded, 3 if a query fails. The engine directory is taken
// from $PERFETTO_ENGINE_DIR (default: ../../target/perfetto-engine, as written by setup.sh).
//
// How it talks to the engine: the bundle is the UI's web worker. It expects a worker global
// scope, synchronously "fetches" the wasm with XMLHttpRequest, and once its onmessage receives
// a MessagePort it forwards every Uint8Array posted to that port to the wasm RPC entry point
// `trace_processor_on_rpc_request`; replies come back through the port. The bytes on that
// pipe are a TraceProcessorRpcStream (protos/perfetto/trace_processor/trace_processor.proto),
// encoded and decoded by hand below.
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
const engineDir = process.env.PERFETTO_ENGINE_DIR ||
  path.resolve(here, '..', '..', 'target', 'perfetto-engine');

// ---- protobuf wire format (only what the RPC needs) ----
function varint(n) {
  let v = BigInt(n);
  const out = [];
  do {
    let b = Number(v & 0x7fn);
    v >>= 7n;
    if (v !== 0n) b |= 0x80;
    out.push(b);
  } while (v !== 0n);
  return out;
}
const tag = (field, wire) => varint((field << 3) | wire);
function lenField(field, bytes) {
  return Uint8Array.from([...tag(field, 2), ...varint(bytes.length), ...bytes]);
}
function concat(parts) {
  const n = parts.reduce((a, p) => a + p.length, 0);
  const out = new Uint8Array(n);
  let o = 0;
  for (const p of parts) { out.set(p, o); o += p.length; }
  return out;
}
const TPM_APPEND_TRACE_DATA = 1, TPM_FINALIZE_TRACE_DATA = 2, TPM_QUERY_STREAMING = 3;

// TraceProcessorRpc { seq = 1; request = 2; append_trace_data = 101; query_args = 103 }
function rpc(seq, method, args) {
  const parts = [Uint8Array.from([...tag(1, 0), ...varint(seq)]),
    Uint8Array.from([...tag(2, 0), ...varint(method)])];
  if (args) parts.push(args);
  // Framed as TraceProcessorRpcStream.msg (field 1).
  return lenField(1, concat(parts));
}

class Reader {
  constructor(buf) { this.b = buf; this.p = 0; }
  eof() { return this.p >= this.b.length; }
  varint() {
    let v = 0n, s = 0n;
    for (;;) {
      if (this.p >= this.b.length) throw new Error('truncated varint');
      const x = this.b[this.p++];
      v |= BigInt(x & 0x7f) << s;
      if (!(x & 0x80)) return v;
      s += 7n;
    }
  }
  // Returns [field, wire, value] with value a BigInt (varint), Uint8Array (len) or DataView.
  next() {
    const k = Number(this.varint());
    const field = k >>> 3, wire = k & 7;
    if (wire === 0) return [field, wire, this.varint()];
    if (wire === 2) {
      const n = Number(this.varint());
      const v = this.b.subarray(this.p, this.p + n);
      if (v.length !== n) throw new Error('truncated field');
      this.p += n;
      return [field, wire, v];
    }
    if (wire === 1) { const v = this.b.subarray(this.p, this.p + 8); this.p += 8; return [field, wire, v]; }
    if (wire === 5) { const v = this.b.subarray(this.p, this.p + 4); this.p += 4; return [field, wire, v]; }
    throw new Error(`unsupported wire type ${wire}`);
  }
}
const utf8 = new TextDecoder();
const toSigned = (v) => BigInt.asIntN(64, v);
const num = (v) => {
  const s = toSigned(v);
  return (s <= BigInt(Number.MAX_SAFE_INTEGER) && s >= BigInt(Number.MIN_SAFE_INTEGER)) ? Number(s) : s.toString();
};

// QueryResult { column_names = 1; error = 2; batch = 3 }
// CellsBatch { cells = 1 (packed); varint_cells = 2 (packed); float64_cells = 3 (packed);
//              blob_cells = 4; string_cells = 5 (NUL-terminated); is_last_batch = 6 }
function decodeBatch(buf, acc) {
  const r = new Reader(buf);
  const cells = [], ints = [], floats = [], blobs = [];
  let strings = [];
  let last = false;
  while (!r.eof()) {
    const [f, w, v] = r.next();
    if (f === 1) {
      if (w === 2) { const rr = new Reader(v); while (!rr.eof()) cells.push(Number(rr.varint())); } else cells.push(Number(v));
    } else if (f === 2) {
      if (w === 2) { const rr = new Reader(v); while (!rr.eof()) ints.push(num(rr.varint())); } else ints.push(num(v));
    } else if (f === 3) {
      const dv = new DataView(v.buffer, v.byteOffset, v.byteLength);
      for (let o = 0; o + 8 <= v.byteLength; o += 8) floats.push(dv.getFloat64(o, true));
    } else if (f === 4) blobs.push(v);
    else if (f === 5) {
      const s = utf8.decode(v);
      strings = s.split('\0');
      if (strings.length && strings[strings.length - 1] === '') strings.pop();
    } else if (f === 6) last = v !== 0n;
  }
  let ii = 0, fi = 0, si = 0, bi = 0;
  for (const c of cells) {
    let val;
    switch (c) {
      case 1: val = null; break;
      case 2: val = ints[ii++]; break;
      case 3: val = floats[fi++]; break;
      case 4: val = strings[si++]; break;
      case 5: val = `<blob ${blobs[bi++].length} bytes>`; break;
      default: throw new Error(`invalid cell type ${c}`);
    }
    acc.cells.push(val);
  }
  return last;
}

// ---- the engine, inside a fake worker scope ----
async function startEngine() {
  const bundle = fs.readFileSync(path.join(engineDir, 'engine_bundle.js'), 'utf8');
  const wasmPath = path.join(engineDir, 'trace_processor.wasm');
  class FakeXhr {
    open(_m, url) { this.url = url; }
    send() {
      // The only file the bundle fetches is the wasm (memory64 is never picked: see below).
      const name = path.basename(String(this.url));
      const file = name.endsWith('.wasm') ? path.join(engineDir, name) : wasmPath;
      const b = fs.readFileSync(file);
      this.response = b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength);
      this.status = 200;
    }
  }
  const scope = globalThis;
  scope.self = scope;
  scope.location = { href: 'file://' + engineDir + '/' };
  // The engine prints progress with console.log; keep stdout for the JSON answer.
  console.log = (...a) => console.error(...a);
  // `process` is shadowed so that the web-only emscripten build does not detect Node.
  const run = new Function('process', 'WorkerGlobalScope', 'XMLHttpRequest', 'window', bundle);
  run(undefined, function WorkerGlobalScope() {}, FakeXhr, undefined);
  if (typeof scope.onmessage !== 'function') throw new Error('engine bundle did not install onmessage');
  const port = {
    onmessage: null,
    replies: [],
    waiters: [],
    postMessage(data) { this.replies.push(data); const w = this.waiters.shift(); if (w) w(); },
  };
  scope.onmessage({ data: port });
  // The wasm is compiled synchronously, but the bridge calls trace_processor_rpc_init from a
  // promise continuation: let it run before the first request.
  await new Promise((r) => setTimeout(r, 0));
  return port;
}

function waitReply(port) {
  if (port.replies.length) return Promise.resolve(port.replies.shift());
  return new Promise((resolve) => port.waiters.push(() => resolve(port.replies.shift())));
}

// Sends one request. The bridge copies it into the wasm heap and calls
// trace_processor_on_rpc_request, which replies synchronously through port.postMessage. An
// exception here means the engine crashed (the bridge then refuses every later request).
function send(port, bytes) {
  port.onmessage({ data: bytes });
}

// Parses TraceProcessorRpcStream reply chunks until a message with response == method
// (possibly several for streaming queries). Returns the list of TraceProcessorRpc fields.
class RpcIn {
  constructor(port) { this.port = port; this.pending = new Uint8Array(0); this.msgs = []; }
  async nextMsg() {
    for (;;) {
      if (this.msgs.length) return this.msgs.shift();
      const chunk = await waitReply(this.port);
      this.pending = concat([this.pending, chunk]);
      // Split complete frames.
      for (;;) {
        const r = new Reader(this.pending);
        try {
          const [f, w, v] = r.next();
          if (f !== 1 || w !== 2) throw new Error(`bad stream frame ${f}/${w}`);
          this.msgs.push(v.slice());
          this.pending = this.pending.subarray(r.p);
        } catch (e) {
          if (String(e).includes('truncated')) break;
          throw e;
        }
        if (!this.pending.length) break;
      }
    }
  }
}
function parseRpc(buf) {
  const r = new Reader(buf);
  const m = { args: {} };
  while (!r.eof()) {
    const [f, , v] = r.next();
    if (f === 3) m.response = Number(v);
    else if (f === 4) m.invalid = Number(v);
    else if (f === 5) m.fatal = utf8.decode(v);
    else if (f >= 100) m.args[f] = v;
  }
  return m;
}

async function main() {
  const [tracePath, ...queries] = process.argv.slice(2);
  if (!tracePath || !queries.length) {
    console.error('usage: node query.mjs TRACE.json SQL [SQL ...]');
    process.exit(64);
  }
  const trace = fs.readFileSync(tracePath);
  const port = await startEngine();
  const input = new RpcIn(port);
  let seq = 0;
  const expect = async (method) => {
    for (;;) {
      const m = parseRpc(await input.nextMsg());
      if (m.fatal) throw new Error(`trace processor fatal error: ${m.fatal}`);
      if (m.invalid !== undefined) throw new Error(`invalid request ${m.invalid}`);
      if (m.response === method) return m;
    }
  };
  // Append in chunks (the bridge's request buffer is 32 MiB).
  const CHUNK = 8 << 20;
  for (let o = 0; o < trace.length; o += CHUNK) {
    send(port, rpc(seq++, TPM_APPEND_TRACE_DATA, lenField(101, trace.subarray(o, o + CHUNK))));
    const m = await expect(TPM_APPEND_TRACE_DATA);
    const res = m.args[201];
    if (res) {
      const r = new Reader(res);
      while (!r.eof()) {
        const [f, , v] = r.next();
        if (f === 2 && v.length) { console.error('append error: ' + utf8.decode(v)); process.exit(2); }
      }
    }
  }
  send(port, rpc(seq++, TPM_FINALIZE_TRACE_DATA));
  await expect(TPM_FINALIZE_TRACE_DATA);

  const results = [];
  let failed = false;
  for (const sql of queries) {
    const q = lenField(103, lenField(1, new TextEncoder().encode(sql)));
    send(port, rpc(seq++, TPM_QUERY_STREAMING, q));
    const acc = { columns: [], cells: [], error: null };
    for (;;) {
      const m = await expect(TPM_QUERY_STREAMING);
      const qr = m.args[203];
      let last = false;
      if (qr) {
        const r = new Reader(qr);
        while (!r.eof()) {
          const [f, , v] = r.next();
          if (f === 1) acc.columns.push(utf8.decode(v));
          else if (f === 2 && v.length) acc.error = utf8.decode(v);
          else if (f === 3) last = decodeBatch(v, acc) || last;
        }
      } else last = true;
      if (last || acc.error) break;
    }
    const n = acc.columns.length;
    const rows = [];
    for (let i = 0; n && i < acc.cells.length; i += n) {
      const row = {};
      acc.columns.forEach((c, j) => { row[c] = acc.cells[i + j]; });
      rows.push(row);
    }
    if (acc.error) failed = true;
    results.push({ sql, columns: acc.columns, rows, error: acc.error });
  }
  process.stdout.write(JSON.stringify({ results }) + '\n');
  process.exit(failed ? 3 : 0);
}

main().catch((e) => { console.error(String(e && e.stack || e)); process.exit(2); });
