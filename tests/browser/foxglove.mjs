// Foxglove's own WebSocket client (@foxglove/ws-protocol) against the appliance, and Foxglove's
// MCAP reader (@mcap/core) on its recording: decodes every message with the schemas the server
// advertises (protobuf FileDescriptorSets, through protobufjs) and checks each GLB inside.
// Used by tests/tests/viewer.rs.
//
//   node foxglove.mjs --url ws://127.0.0.1:8765 [--until-closed] [--seconds S]
//   node foxglove.mjs --mcap FILE
//
// Prints one JSON object on stdout.
import wsProtocol from '@foxglove/ws-protocol';
import { McapIndexedReader } from '@mcap/core';
import protobuf from 'protobufjs';
import descriptor from 'protobufjs/ext/descriptor/index.js';
import WebSocket from 'ws';
import { open } from 'node:fs/promises';

const { FoxgloveClient } = wsProtocol;
const arg = (name, dflt) => {
  const i = process.argv.indexOf(`--${name}`);
  return i < 0 ? dflt : process.argv[i + 1];
};
const flag = (name) => process.argv.includes(`--${name}`);

/// A protobuf type from a base64 or binary FileDescriptorSet.
function protoType(schemaName, bytes) {
  const set = descriptor.FileDescriptorSet.decode(bytes);
  return protobuf.Root.fromDescriptor(set).lookupType(schemaName);
}

/// Checks a GLB container: magic, version, length, and a JSON chunk with at least one mesh.
function checkGlb(data) {
  const b = Buffer.from(data.buffer, data.byteOffset, data.byteLength);
  if (b.length < 20 || b.toString('latin1', 0, 4) !== 'glTF') return 'no glTF magic';
  if (b.readUInt32LE(4) !== 2) return `version ${b.readUInt32LE(4)}`;
  if (b.readUInt32LE(8) !== b.length) return `length ${b.readUInt32LE(8)} of ${b.length}`;
  const jsonLen = b.readUInt32LE(12);
  if (b.readUInt32LE(16) !== 0x4e4f534a) return 'first chunk is not JSON';
  const gltf = JSON.parse(b.toString('utf8', 20, 20 + jsonLen));
  if (!gltf.meshes || gltf.meshes.length < 1) return 'no mesh';
  const binAt = 20 + jsonLen;
  const binLen = b.readUInt32LE(binAt);
  for (const v of gltf.bufferViews || []) {
    if ((v.byteOffset || 0) + v.byteLength > binLen) return 'a buffer view beyond the binary chunk';
  }
  return null;
}

/// What one stream of messages (live or recorded) said.
function tally() {
  const t = {
    scene_updates: 0, entities: 0, deletions: 0, glb_ok: 0, glb_bad: [], ids: new Map(),
    transforms: 0, frames: new Set(), images: 0, jpeg_ok: 0, status: 0, status_ok: 0, decode_errors: [],
  };
  t.take = (topic, type, encoding, data) => {
    try {
      if (topic === '/endo/status') {
        t.status++;
        if (encoding === 'json' && typeof JSON.parse(Buffer.from(data).toString('utf8')).fps === 'number') t.status_ok++;
        return;
      }
      const m = type.toObject(type.decode(data), { longs: Number, bytes: Buffer, defaults: true });
      if (topic === '/endo/scene') {
        t.scene_updates++;
        for (const d of m.deletions) { t.deletions++; t.ids.delete(d.id); }
        for (const e of m.entities) {
          t.entities++;
          if (e.frameId !== 'endo_world') t.glb_bad.push(`${e.id}: frame ${e.frameId}`);
          for (const model of e.models) {
            if (model.mediaType !== 'model/gltf-binary') { t.glb_bad.push(`${e.id}: ${model.mediaType}`); continue; }
            const bad = checkGlb(model.data);
            if (bad) t.glb_bad.push(`${e.id}: ${bad}`); else t.glb_ok++;
          }
          const version = Number((e.metadata.find((kv) => kv.key === 'version') || {}).value);
          const old = t.ids.get(e.id);
          if (!(old > version)) t.ids.set(e.id, version);
        }
      } else if (topic === '/endo/camera') {
        t.transforms++;
        t.frames.add(`${m.parentFrameId}>${m.childFrameId}`);
      } else if (topic === '/endo/keyframe') {
        t.images++;
        if (m.format === 'jpeg' && m.data[0] === 0xff && m.data[1] === 0xd8) t.jpeg_ok++;
      }
    } catch (e) {
      t.decode_errors.push(`${topic}: ${e}`);
    }
  };
  t.summary = () => ({
    scene_updates: t.scene_updates, entities: t.entities, deletions: t.deletions, glb_ok: t.glb_ok,
    glb_bad: t.glb_bad.slice(0, 10), ids: Object.fromEntries([...t.ids].sort()), transforms: t.transforms,
    frames: [...t.frames], images: t.images, jpeg_ok: t.jpeg_ok, status: t.status, status_ok: t.status_ok,
    decode_errors: t.decode_errors.slice(0, 10),
  });
  return t;
}

async function readMcap(path) {
  const fh = await open(path, 'r');
  const size = (await fh.stat()).size;
  const readable = {
    size: async () => BigInt(size),
    read: async (offset, length) => {
      const buf = new Uint8Array(Number(length));
      await fh.read(buf, 0, Number(length), Number(offset));
      return buf;
    },
  };
  const reader = await McapIndexedReader.Initialize({ readable });
  const t = tally();
  const types = new Map();
  for (const [id, ch] of reader.channelsById) {
    const schema = reader.schemasById.get(ch.schemaId);
    types.set(id, { topic: ch.topic, encoding: ch.messageEncoding,
      type: schema && schema.encoding === 'protobuf' ? protoType(schema.name, schema.data) : null });
  }
  for await (const msg of reader.readMessages()) {
    const c = types.get(msg.channelId);
    t.take(c.topic, c.type, c.encoding, msg.data);
  }
  await fh.close();
  return { channels: [...types.values()].map((c) => c.topic).sort(), ...t.summary() };
}

async function live(url) {
  const ws = new WebSocket(url, ['foxglove.sdk.v1']);
  const client = new FoxgloveClient({ ws });
  const t = tally();
  const subs = new Map();
  const advertised = [];
  let opened = false;
  let serverInfo = null;
  const closed = new Promise((resolve) => {
    client.on('close', () => resolve());
    client.on('error', () => resolve());
  });
  client.on('open', () => { opened = true; });
  client.on('serverInfo', (info) => { serverInfo = info; });
  client.on('advertise', (channels) => {
    for (const ch of channels) {
      advertised.push({ topic: ch.topic, encoding: ch.encoding, schemaName: ch.schemaName });
      const type = ch.encoding === 'protobuf'
        ? protoType(ch.schemaName, Buffer.from(ch.schema, 'base64')) : null;
      const id = client.subscribe(ch.id);
      subs.set(id, { topic: ch.topic, encoding: ch.encoding, type });
    }
  });
  client.on('message', ({ subscriptionId, data }) => {
    const s = subs.get(subscriptionId);
    if (s) t.take(s.topic, s.type, s.encoding, new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
  });
  const seconds = Number(arg('seconds', '120'));
  await Promise.race([closed, new Promise((r) => setTimeout(r, seconds * 1000))]);
  const protocol = ws.protocol;
  ws.terminate();
  return { opened, protocol, server: serverInfo && serverInfo.name, advertised, ...t.summary() };
}

let result;
try {
  result = arg('mcap') ? await readMcap(arg('mcap')) : await live(arg('url'));
} catch (e) {
  result = { failure: String(e && e.stack ? e.stack : e) };
}
console.log(JSON.stringify(result));
process.exit(result.failure ? 1 : 0);
