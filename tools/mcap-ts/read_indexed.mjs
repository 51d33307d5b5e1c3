// Reads an MCAP file with the official TypeScript indexed reader (McapIndexedReader, what
// Foxglove uses to seek) and prints one JSON object: the message count per topic as read
// through the chunk and message indexes, the summary's statistics and index sizes.
//   node tools/mcap-ts/read_indexed.mjs FILE.mcap
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";

const path = process.argv[2];
if (!path) {
  console.error("usage: node read_indexed.mjs FILE.mcap");
  process.exit(2);
}
const handle = await open(path, "r");
try {
  const reader = await McapIndexedReader.Initialize({
    readable: new FileHandleReadable(handle),
    decompressHandlers: await loadDecompressHandlers(),
  });
  const perTopic = {};
  let messages = 0;
  let lastLogTime = -1n;
  let ordered = true;
  for await (const msg of reader.readMessages()) {
    const topic = reader.channelsById.get(msg.channelId)?.topic ?? "?";
    perTopic[topic] = (perTopic[topic] ?? 0) + 1;
    messages += 1;
    if (msg.logTime < lastLogTime) ordered = false;
    lastLogTime = msg.logTime;
  }
  const stats = reader.statistics;
  const schemas = {};
  for (const [, ch] of reader.channelsById) {
    const s = reader.schemasById.get(ch.schemaId);
    schemas[ch.topic] = { messageEncoding: ch.messageEncoding, schema: s ? s.name : "", schemaEncoding: s ? s.encoding : "" };
  }
  console.log(JSON.stringify({
    messages,
    topics: perTopic,
    ordered,
    chunks: reader.chunkIndexes.length,
    compression: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
    statistics: stats ? { messageCount: Number(stats.messageCount), channelCount: stats.channelCount,
                          chunkCount: stats.chunkCount } : null,
    channels: schemas,
  }));
} finally {
  await handle.close();
}
