// Connects to a Telefield live view with Foxglove's own reference client
// (@foxglove/ws-protocol's FoxgloveClient over `ws`, subprotocol foxglove.websocket.v1),
// subscribes to every advertised channel and decodes one message of each with the schema
// the server advertised for it: protobuf channels through protobufjs from the channel's
// FileDescriptorSet, JSON channels with JSON.parse. Prints one JSON object; exits 1 when
// a channel gave no decodable message within the time limit, when a required topic was
// not advertised, or when the server offers anything a read-only view must not.
//
// Its packages are installed beside it (`npm ci` in deploy/foxglove; .ci/run does).
//
// With --watch it stays connected, decoding everything, for the whole time (the
// follower's service bench attaches it so).
//
//   node deploy/foxglove/check-live-view.mjs ws://127.0.0.1:PORT [--seconds 20] [--watch] [--require TOPIC]...
import { connect, decoderFor } from "./live-client.mjs";

const args = process.argv.slice(2);
const url = args[0];
let seconds = 20;
let watch = false;
const required = [];
for (let i = 1; i < args.length; i += 2) {
  if (args[i] === "--seconds") seconds = Number(args[i + 1]);
  else if (args[i] === "--require") required.push(args[i + 1]);
  else if (args[i] === "--watch") {
    watch = true;
    i -= 1;
  } else throw new Error(`unknown argument ${args[i]}`);
}

const { socket, client } = connect(url);
const channels = new Map(); // subscription id -> { channel, decode }
const topics = {};
const failures = [];
let serverInfo = null;

function finish() {
  for (const topic of required) {
    if (!(topic in topics)) failures.push(`${topic}: not advertised`);
  }
  for (const [topic, entry] of Object.entries(topics)) {
    if (entry.messages === 0) failures.push(`${topic}: no message within ${seconds} s`);
  }
  const caps = serverInfo?.capabilities ?? [];
  for (const forbidden of ["clientPublish", "services", "parameters", "parametersSubscribe"]) {
    if (caps.includes(forbidden)) failures.push(`the server offers ${forbidden}: not read only`);
  }
  console.log(
    JSON.stringify({ server: serverInfo?.name, subprotocol: socket.protocol, capabilities: caps, topics, failures }, null, 1),
  );
  client.close();
  process.exit(failures.length === 0 ? 0 : 1);
}

const timer = setTimeout(finish, seconds * 1000);
client.on("serverInfo", (info) => {
  serverInfo = info;
});
client.on("error", (e) => {
  failures.push(`connection: ${e?.message ?? e}`);
  clearTimeout(timer);
  finish();
});
client.on("advertise", (advertised) => {
  for (const channel of advertised) {
    if (channel.topic in topics) continue;
    topics[channel.topic] = { schema: channel.schemaName, encoding: channel.encoding, messages: 0 };
    try {
      const decode = decoderFor(channel);
      channels.set(client.subscribe(channel.id), { channel, decode });
    } catch (e) {
      failures.push(`${channel.topic}: ${e.message}`);
    }
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const sub = channels.get(subscriptionId);
  if (!sub) return;
  const entry = topics[sub.channel.topic];
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  try {
    const decoded = sub.decode(bytes);
    if (entry.messages === 0) entry.first = Object.keys(decoded).sort().slice(0, 8);
    entry.messages += 1;
  } catch (e) {
    failures.push(`${sub.channel.topic}: ${e.message}`);
  }
  if (!watch && Object.values(topics).every((t) => t.messages > 0) && required.every((t) => t in topics)) {
    clearTimeout(timer);
    finish();
  }
});
