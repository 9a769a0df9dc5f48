// A Foxglove WebSocket client for tests/test_live.py: @foxglove/ws-protocol's FoxgloveClient over the `ws` package.
//
// node client.mjs URL --topic /scan --count N [--set JSON]... [--await-param '["NAME", VALUE]'] [--timeout S] [--quiet]
//
// Subscribes to --topic, prints every message on it as a JSON line {"event": "message", "topic", "log_time",
// "data"} (data: the payload as text, byte for byte) until --count have arrived; each --set (a JSON object of
// parameter values) is sent as one setParameters request after the first message, one at a time, and the server's
// answer printed as {"event": "parameterValues", ...}; --await-param subscribes to that parameter's updates and
// also waits for one the server pushes with that value. Also prints "open" (with the negotiated subprotocol),
// "serverInfo", "advertise" (every channel, with its schema) and "status" lines. --quiet: no message lines (the
// bench's client, bench/bench_live.py). Exit 0 when done, 1 on error or timeout.
import wsProtocol from "@foxglove/ws-protocol"; // CommonJS: no named exports under ESM

import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const args = process.argv.slice(2);
const url = args.shift();
let topic = "/scan";
let count = 10;
let timeoutS = 30;
let quiet = false;
let awaitParam = null; // [name, value]: also wait for a pushed parameter update with this value
const sets = [];
while (args.length) {
  const flag = args.shift();
  if (flag === "--quiet") {
    quiet = true;
    continue;
  }
  const value = args.shift();
  if (flag === "--topic") topic = value;
  else if (flag === "--count") count = Number(value);
  else if (flag === "--timeout") timeoutS = Number(value);
  else if (flag === "--set") sets.push(JSON.parse(value));
  else if (flag === "--await-param") awaitParam = JSON.parse(value);
  else throw new Error(`unknown option ${flag}`);
}

const print = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");
const fail = (why) => {
  print({ event: "error", error: String(why) });
  process.exit(1);
};
setTimeout(() => fail(`timeout after ${timeoutS} s`), timeoutS * 1000).unref();

// The SDK's server negotiates `foxglove.sdk.v1`; the client's default `foxglove.websocket.v1` alone gets HTTP 400.
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL, "foxglove.sdk.v1"]);
const client = new FoxgloveClient({ ws });
const decoder = new TextDecoder();
const subscriptions = new Map();
let received = 0;
let nextSet = 0;
let waitingFor = null;

function sendNextSet() {
  if (waitingFor !== null || nextSet >= sets.length) return;
  const values = sets[nextSet];
  waitingFor = `set-${nextSet}`;
  nextSet += 1;
  client.setParameters(
    Object.entries(values).map(([name, value]) => ({ name, value })),
    waitingFor,
  );
}

let closing = false;
function finish() {
  // A closing handshake, so the server sees a clean close (1 s at most), then exit.
  closing = true;
  client.close();
  setTimeout(() => process.exit(0), 1000).unref();
}
process.on("SIGTERM", finish);

function maybeDone() {
  if (!closing && received >= count && nextSet >= sets.length && waitingFor === null && awaitParam === null) finish();
}

client.on("open", () => print({ event: "open", protocol: ws.protocol }));
client.on("error", (err) => fail(err?.message ?? err));
client.on("close", (ev) => {
  if (closing) process.exit(0);
  fail(`closed early (code ${ev?.code})`);
});
client.on("serverInfo", (info) => {
  print({ event: "serverInfo", name: info.name, capabilities: info.capabilities });
  if (awaitParam !== null) client.subscribeParameterUpdates([awaitParam[0]]);
});
client.on("status", (msg) => print({ event: "status", level: msg.level, message: msg.message }));
client.on("advertise", (channels) => {
  for (const channel of channels) {
    const { topic: name, schemaName, schemaEncoding, encoding, schema } = channel;
    print({ event: "advertise", topic: name, schemaName, schemaEncoding, encoding, schema });
    if (name === topic) subscriptions.set(client.subscribe(channel.id), name);
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const name = subscriptions.get(subscriptionId);
  if (name === undefined || received >= count) return;
  received += 1;
  if (!quiet) print({ event: "message", topic: name, log_time: timestamp.toString(), data: decoder.decode(data) });
  sendNextSet();
  maybeDone();
});
client.on("parameterValues", (msg) => {
  print({ event: "parameterValues", id: msg.id ?? null, parameters: msg.parameters });
  const pushed = msg.id === undefined && awaitParam !== null;
  if (pushed && msg.parameters.some((p) => p.name === awaitParam[0] && p.value === awaitParam[1])) awaitParam = null;
  if (msg.id !== undefined && msg.id === waitingFor) {
    waitingFor = null;
    sendNextSet();
  }
  maybeDone();
});
