// Independent MCAP reader for the tests: reads a file with @mcap/core (the reference
// TypeScript library Foxglove uses) and prints, as JSON, what a viewer would see.
//
//   node read.mjs FILE.mcap
//   -> {"messages": N, "topics": {topic: {count, encoding, schema, schemaEncoding, badJson,
//       badProto, last}}, "metadata": [name, ...], "rootIsObject": {schemaName: bool}}
//
// It uses the indexed reader (footer, summary and chunk indexes must be valid) and checks
// CRCs, so a file that reads here is a complete, well-formed MCAP file. Protobuf channels
// are decoded as Foxglove decodes them: protobufjs, with the type built from the channel's
// own FileDescriptorSet; `last` is the topic's last message as protobufjs reads it.
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

const path = process.argv[2];
if (!path) {
  console.error("usage: node read.mjs FILE.mcap");
  process.exit(2);
}
const handle = await open(path, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, size) => {
    const buf = Buffer.alloc(Number(size));
    await handle.read(buf, 0, Number(size), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
});

const topics = {};
const text = new TextDecoder();
const types = new Map();
function protoType(schema) {
  if (!types.has(schema.id)) {
    const set = descriptor.FileDescriptorSet.decode(schema.data);
    types.set(schema.id, protobuf.Root.fromDescriptor(set).lookupType(schema.name));
  }
  return types.get(schema.id);
}
let messages = 0;
for await (const msg of reader.readMessages({ validateCrcs: true })) {
  const channel = reader.channelsById.get(msg.channelId);
  const schema = reader.schemasById.get(channel.schemaId);
  const t = (topics[channel.topic] ??= {
    count: 0,
    encoding: channel.messageEncoding,
    schema: schema?.name ?? null,
    schemaEncoding: schema?.encoding ?? null,
    badJson: 0,
    badProto: 0,
    last: null,
  });
  t.count += 1;
  messages += 1;
  if (channel.messageEncoding === "json") {
    try {
      JSON.parse(text.decode(msg.data));
    } catch {
      t.badJson += 1;
    }
  } else if (channel.messageEncoding === "protobuf") {
    try {
      const type = protoType(schema);
      const decoded = type.decode(msg.data);
      if (type.verify(decoded) !== null) throw new Error("does not verify");
      t.last = type.toObject(decoded, { longs: Number, enums: String, defaults: true });
    } catch {
      t.badProto += 1;
    }
  }
}
const rootIsObject = {};
for (const schema of reader.schemasById.values()) {
  if (schema.encoding === "jsonschema") {
    rootIsObject[schema.name] = JSON.parse(text.decode(schema.data)).type === "object";
  }
}
const metadata = [];
for await (const m of reader.readMetadata()) metadata.push(m.name);
await handle.close();
console.log(JSON.stringify({ messages, topics, metadata, rootIsObject }));
