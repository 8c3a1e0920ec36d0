// Reads a gaslift-twin MCAP recording with @mcap/core's McapIndexedReader (the parser the
// Foxglove app uses): summary, chunk indexes, every message with chunk CRCs validated, and
// every JSON message parsed. Prints one JSON line: {"messages": N, "topics": {topic: n}, ...}.
// Exit code 1 (with the error on stderr) if anything fails.
//
// Usage: node read_mcap.mjs FILE.mcap      (after `npm ci` in this directory)

import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import zstd from "@foxglove/wasm-zstd";

const path = process.argv[2];
if (!path) {
  console.error("usage: node read_mcap.mjs FILE.mcap");
  process.exit(2);
}

const fh = await open(path, "r");
const readable = {
  size: async () => BigInt((await fh.stat()).size),
  read: async (offset, size) => {
    const buf = new Uint8Array(Number(size));
    const { bytesRead } = await fh.read(buf, 0, Number(size), Number(offset));
    if (bytesRead !== Number(size)) {
      throw new Error(`short read at ${offset}: ${bytesRead} of ${size} bytes`);
    }
    return buf;
  },
};

try {
  await zstd.isLoaded;
  const reader = await McapIndexedReader.Initialize({
    readable,
    decompressHandlers: {
      zstd: (buffer, decompressedSize) => zstd.decompress(buffer, Number(decompressedSize)),
    },
  });
  const topics = {};
  const seqByTopic = {};
  let messages = 0;
  let jsonParsed = 0;
  const decoder = new TextDecoder("utf-8", { fatal: true });
  for await (const msg of reader.readMessages({ validateCrcs: true })) {
    const channel = reader.channelsById.get(msg.channelId);
    if (!channel) throw new Error(`message on unknown channel ${msg.channelId}`);
    topics[channel.topic] = (topics[channel.topic] ?? 0) + 1;
    if (channel.messageEncoding === "json") {
      const value = JSON.parse(decoder.decode(msg.data));
      jsonParsed += 1;
      if (channel.topic.endsWith("/plant/meas")) {
        (seqByTopic[channel.topic] ??= []).push(value.seq);
      }
    }
    messages += 1;
  }
  const schemas = [...reader.schemasById.values()].map((s) => `${s.name}:${s.encoding}`).sort();
  const measSeq = Object.values(seqByTopic)[0] ?? [];
  console.log(
    JSON.stringify({
      messages,
      json_parsed: jsonParsed,
      topics,
      schemas,
      chunks: reader.chunkIndexes.length,
      compression: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
      statistics_messages: reader.statistics ? Number(reader.statistics.messageCount) : null,
      meas_seq_first: measSeq[0] ?? null,
      meas_seq_last: measSeq[measSeq.length - 1] ?? null,
      meas_seq_in_order: measSeq.every((s, i) => i === 0 || s === measSeq[i - 1] + 1),
    }),
  );
} catch (e) {
  console.error(`read_mcap: ${path}: ${e?.stack ?? e}`);
  process.exitCode = 1;
} finally {
  await fh.close();
}
