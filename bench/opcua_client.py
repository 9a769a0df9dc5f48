"""The bench's OPC UA client, a process of its own as a SCADA would be: subscribes to every variable under the
plant object at the scan period over Basic256Sha256, counts the data changes, prints them as JSON when told to
stop (a line on stdin) or after its time limit.

    python bench/opcua_client.py URL CERT KEY USER PASSWORD PERIOD_MS LIMIT_S
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from typing import Any

from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256


class Counter:
    def __init__(self) -> None:
        self.changes = 0

    def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
        self.changes += 1


async def variables(node: Any) -> list[Any]:
    out = []
    for child in await node.get_children():
        if await child.read_node_class() == ua.NodeClass.Variable:
            out.append(child)
        out += await variables(child)
    return out


async def main(url: str, cert: str, key: str, user: str, password: str, period_ms: float, limit_s: float) -> None:
    c = Client(url, timeout=10)
    c.application_uri = "urn:phplc:bench-client"
    await c.set_security(SecurityPolicyBasic256Sha256, cert, key)
    c.set_user(user)
    c.set_password(password)
    await c.connect()
    try:
        ns = await c.get_namespace_index("urn:phplc:opcua")
        plant = (await c.nodes.objects.get_children())[-1]
        assert (await plant.read_browse_name()).NamespaceIndex == ns
        nodes = await variables(plant)
        h = Counter()
        sub = await c.create_subscription(period_ms, h)
        await sub.subscribe_data_change(nodes, sampling_interval=period_ms)
        print(json.dumps({"subscribed": len(nodes)}), flush=True)
        t0 = time.monotonic()
        loop = asyncio.get_running_loop()
        line = loop.run_in_executor(None, sys.stdin.readline)
        await asyncio.wait_for(line, limit_s)
        print(json.dumps({"changes": h.changes, "seconds": time.monotonic() - t0}), flush=True)
    finally:
        await c.disconnect()


if __name__ == "__main__":
    a = sys.argv[1:]
    asyncio.run(main(a[0], a[1], a[2], a[3], a[4], float(a[5]), float(a[6])))
