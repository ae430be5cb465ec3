// What the live-view scripts share (check-live-view.mjs, snapshot-live-view.mjs):
// a connection through Foxglove's reference client (@foxglove/ws-protocol's
// FoxgloveClient over `ws`) and a decoder per channel from the schema the server
// advertised for it (protobuf through protobufjs from the channel's FileDescriptorSet,
// JSON with JSON.parse).
import wsProtocol from "@foxglove/ws-protocol";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import WebSocket from "ws";

// The package is CommonJS: its named exports come through the default one.
const { FoxgloveClient } = wsProtocol;

// The Foxglove SDK's server (0.30) names the protocol foxglove.sdk.v1: the same messages
// as foxglove.websocket.v1 (inline schemas), which this client speaks and offers first.
// Which one was agreed is `socket.protocol`.
export function connect(url) {
  const socket = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL, "foxglove.sdk.v1"]);
  return { socket, client: new FoxgloveClient({ ws: socket }) };
}

// A function from a message's bytes to the object, for `channel` as advertised;
// `toObject` is protobufjs's conversion options (fields keep the schema's own,
// snake_case names either way).
export function decoderFor(channel, toObject = { defaults: false }) {
  if (channel.encoding === "json") {
    const text = new TextDecoder();
    return (bytes) => JSON.parse(text.decode(bytes));
  }
  if (channel.encoding === "protobuf") {
    const set = descriptor.FileDescriptorSet.decode(Buffer.from(channel.schema, "base64"));
    const type = protobuf.Root.fromDescriptor(set).lookupType(channel.schemaName);
    return (bytes) => type.toObject(type.decode(bytes), toObject);
  }
  throw new Error(`${channel.topic}: no decoder for encoding ${channel.encoding}`);
}
