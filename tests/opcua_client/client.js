// An independent OPC UA client (node-opcua, not asyncua) for tests/test_opcua_hil.py.
// usage: node client.js ENDPOINT USER PASSWORD MACHINE WATCH_S [until-stdin-closes]
// Connects with Basic256Sha256 / SignAndEncrypt and a user name + password, browses
// Objects/Machines/<machine> by browse name, prints one JSON line with what it found, then
// one JSON line per change of CurrentLayer / MachineryItemState for WATCH_S seconds (or, with the 6th
// argument, until its stdin closes, whichever comes first), then {"done": true}.
"use strict";
const path = require("path");
const os = require("os");
const fs = require("fs");
const {
  OPCUAClient, MessageSecurityMode, SecurityPolicy, UserTokenType, AttributeIds,
  OPCUACertificateManager, TimestampsToReturn,
} = require("node-opcua");

const [endpoint, user, password, machine, watchS, untilStdin] = process.argv.slice(2);
const out = (o) => process.stdout.write(JSON.stringify(o) + "\n");

async function childByName(session, nodeId, name) {
  const r = await session.browse(nodeId);
  const ref = (r.references || []).find((x) => x.browseName.name === name);
  if (!ref) throw new Error(`no ${name} under ${nodeId.toString()}: ${(r.references || []).map((x) => x.browseName.toString()).join(", ")}`);
  return ref;
}

async function pathTo(session, names) {
  let id = "ns=0;i=85"; // Objects
  const refs = [];
  for (const n of names) {
    const ref = await childByName(session, id, n);
    refs.push(ref);
    id = ref.nodeId;
  }
  return refs[refs.length - 1];
}

(async () => {
  const root = fs.mkdtempSync(path.join(os.tmpdir(), "opcua-client-pki-"));
  const certificateManager = new OPCUACertificateManager({ rootFolder: root, automaticallyAcceptUnknownCertificate: true });
  const client = OPCUAClient.create({
    applicationName: "helixhost-test-client", connectionStrategy: { maxRetry: 2, initialDelay: 500 },
    securityMode: MessageSecurityMode.SignAndEncrypt, securityPolicy: SecurityPolicy.Basic256Sha256,
    endpointMustExist: false, clientCertificateManager: certificateManager, keepSessionAlive: true,
  });
  try {
    await client.connect(endpoint);
    const identity = user === "-" ? { type: UserTokenType.Anonymous } : { type: UserTokenType.UserName, userName: user, password };
    const session = await client.createSession(identity);
    const base = ["Machines", machine];
    const read = async (names) => {
      const ref = await pathTo(session, [...base, ...names]);
      const dv = await session.read({ nodeId: ref.nodeId, attributeId: AttributeIds.Value });
      const v = dv.value.value;
      return { ns: ref.browseName.namespaceIndex, value: v && v.text !== undefined ? v.text : v };
    };
    const nsArray = (await session.read({ nodeId: "ns=0;i=2255", attributeId: AttributeIds.Value })).value.value;
    const found = {
      namespaces: nsArray,
      technology: await read(["Identification", "AMTechnologyIdentifier"]),
      manufacturer: await read(["Identification", "Manufacturer"]),
      state: await read(["MachineryItemState", "CurrentState"]),
      layer: await read(["JobManagement", "CurrentJob", "CurrentRun", "CurrentLayer"]),
      binder_lot: await read(["Equipment", "Materials", "Binder", "Identifier"]),
      alarms: await read(["Notification", "ActiveAlarms"]),
    };
    out({ found });
    const layerRef = await pathTo(session, [...base, "JobManagement", "CurrentJob", "CurrentRun", "CurrentLayer"]);
    const stateRef = await pathTo(session, [...base, "MachineryItemState", "CurrentState"]);
    const sub = await session.createSubscription2({ requestedPublishingInterval: 200, requestedMaxKeepAliveCount: 20,
      requestedLifetimeCount: 100, publishingEnabled: true });
    for (const [what, ref] of [["layer", layerRef], ["state", stateRef]]) {
      const item = await sub.monitor({ nodeId: ref.nodeId, attributeId: AttributeIds.Value },
        { samplingInterval: 100, discardOldest: true, queueSize: 10 }, TimestampsToReturn.Both);
      item.on("changed", (dv) => {
        const v = dv.value.value;
        out({ change: what, value: v && v.text !== undefined ? v.text : v, t: Date.now() / 1000 });
      });
    }
    out({ subscribed: true });
    await new Promise((r) => {
      setTimeout(r, Number(watchS) * 1000);
      if (untilStdin) { process.stdin.on("end", r); process.stdin.on("close", r); process.stdin.resume(); }
    });
    await sub.terminate();
    await session.close();
    await client.disconnect();
    out({ done: true });
    process.exit(0);
  } catch (e) {
    out({ error: String(e && e.message || e) });
    try { await client.disconnect(); } catch (_) { /* */ }
    process.exit(2);
  }
})();
