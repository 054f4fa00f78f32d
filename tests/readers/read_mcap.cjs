// Reads an MCAP file with @mcap/core (a reader no one here wrote), checks
// every foxglove.* message against Foxglove's official JSON Schemas from
// @foxglove/schemas, and every other message against the schema the file
// itself carries. Prints a JSON summary.
//
//     node tests/readers/read_mcap.cjs FILE

const fs = require("node:fs");
const { McapIndexedReader } = require("@mcap/core");
const foxglove = require("@foxglove/schemas/jsonschema");
const Ajv = require("ajv");
const Ajv2020 = require("ajv/dist/2020");
const fzstd = require("fzstd");
const lz4 = require("lz4js");

async function main(path) {
  const fd = fs.openSync(path, "r");
  const size = BigInt(fs.fstatSync(fd).size);
  const readable = {
    size: async () => size,
    read: async (offset, length) => {
      const buf = Buffer.alloc(Number(length));
      fs.readSync(fd, buf, 0, Number(length), Number(offset));
      return new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength);
    },
  };
  const reader = await McapIndexedReader.Initialize({
    readable,
    decompressHandlers: {
      zstd: (data, decompressedSize) => fzstd.decompress(data, new Uint8Array(Number(decompressedSize))),
      lz4: (data, decompressedSize) => lz4.decompress(data, Number(decompressedSize)),
    },
  });

  const official = new Ajv({ strict: false, logger: false });
  const own = new Ajv2020({ strict: false, logger: false });
  // The validators can fail: an entity without its primitives is refused.
  const broken = { deletions: [], entities: [{ id: "x" }] };
  const selfCheck = !official.validate(foxglove.SceneUpdate, broken);
  const validators = new Map();
  // Whether each foxglove.* channel carries Foxglove's official schema, as
  // @foxglove/schemas publishes it.
  const officialEmbedded = {};
  for (const channel of reader.channelsById.values()) {
    const schema = reader.schemasById.get(channel.schemaId);
    let validate;
    if (schema.name.startsWith("foxglove.")) {
      const key = schema.name.slice("foxglove.".length);
      if (!foxglove[key]) throw new Error(`no official schema for ${schema.name}`);
      const embedded = JSON.parse(new TextDecoder().decode(schema.data));
      officialEmbedded[channel.topic] = require("node:util").isDeepStrictEqual(embedded, foxglove[key]);
      validate = official.compile(foxglove[key]);
    } else {
      validate = own.compile(JSON.parse(new TextDecoder().decode(schema.data)));
    }
    validators.set(channel.id, validate);
  }

  const topics = {};
  let lastTime = 0n;
  let inOrder = true;
  let invalid = 0;
  let firstInvalid = null;
  for await (const m of reader.readMessages()) {
    const channel = reader.channelsById.get(m.channelId);
    const schema = reader.schemasById.get(channel.schemaId);
    const t = (topics[channel.topic] ??= {
      count: 0,
      schema: schema.name,
      schema_encoding: schema.encoding,
      message_encoding: channel.messageEncoding,
    });
    t.count += 1;
    if (m.logTime < lastTime) inOrder = false;
    lastTime = m.logTime;
    const value = JSON.parse(new TextDecoder().decode(m.data));
    const validate = validators.get(m.channelId);
    if (!validate(value)) {
      invalid += 1;
      firstInvalid ??= { topic: channel.topic, errors: validate.errors.slice(0, 3) };
    }
  }
  const stats = reader.statistics;
  console.log(
    JSON.stringify({
      topics,
      in_order: inOrder,
      self_check: selfCheck,
      invalid,
      first_invalid: firstInvalid,
      message_count: stats ? Number(stats.messageCount) : null,
      chunks: reader.chunkIndexes.length,
      compression: [...new Set(reader.chunkIndexes.map((c) => c.compression))].sort(),
      metadata_indexes: reader.metadataIndexes.length,
      official_schemas_embedded: officialEmbedded,
    }),
  );
}

main(process.argv[2]).catch((e) => {
  console.error(e);
  process.exit(1);
});
