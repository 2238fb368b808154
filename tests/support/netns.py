"""Linux network namespaces as separate machines (the "several hosts" tests)."""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid


def _run_root(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(argv, check=True, capture_output=True, text=True, timeout=30)


def netns_capable() -> str | None:
    """None if this machine can make network namespaces and veth pairs, else why not."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if not shutil.which("ip"):
        return "the `ip` command (iproute2) is not installed"
    name = f"qnprobe{uuid.uuid4().hex[:6]}"
    try:
        _run_root("ip", "netns", "add", name)
        _run_root("ip", "netns", "del", name)
    except (subprocess.CalledProcessError, OSError) as e:
        return f"`ip netns add` does not work here: {e}"
    return None


class Hosts:
    """Network namespaces as separate machines: a `hub` (the learner's host) joined to each
    other host by its own veth pair on its own /24 (10.77.<k>.0/24: hub .1, host .2)."""

    def __init__(self) -> None:
        self.tag = uuid.uuid4().hex[:6]
        self.namespaces: list[str] = []
        self.links: dict[str, tuple[str, str, str]] = {}  # host -> (hub dev, hub ip, host ip)
        self.hub = self._add_namespace("hub")

    def _add_namespace(self, role: str) -> str:
        ns = f"qn{self.tag}{role}"
        _run_root("ip", "netns", "add", ns)
        self.namespaces.append(ns)
        _run_root("ip", "-n", ns, "link", "set", "lo", "up")
        return ns

    def add_host(self, role: str) -> str:
        """A new namespace linked to the hub; returns its name."""
        ns = self._add_namespace(role)
        k = len(self.links) + 1
        hub_dev, host_dev = f"h{self.tag}{k}", f"v{self.tag}{k}"
        _run_root("ip", "link", "add", hub_dev, "netns", self.hub, "type", "veth",
                  "peer", "name", host_dev, "netns", ns)
        hub_ip, host_ip = f"10.77.{k}.1", f"10.77.{k}.2"
        _run_root("ip", "-n", self.hub, "addr", "add", f"{hub_ip}/24", "dev", hub_dev)
        _run_root("ip", "-n", ns, "addr", "add", f"{host_ip}/24", "dev", host_dev)
        _run_root("ip", "-n", self.hub, "link", "set", hub_dev, "up")
        _run_root("ip", "-n", ns, "link", "set", host_dev, "up")
        self.links[ns] = (hub_dev, hub_ip, host_ip)
        return ns

    def hub_address(self, host: str) -> str:
        """The hub's (learner's) address as `host` reaches it."""
        return self.links[host][1]

    def set_link(self, host: str, up: bool) -> None:
        """Cut (or restore) the cable between `host` and the hub."""
        _run_root("ip", "-n", self.hub, "link", "set", self.links[host][0],
                  "up" if up else "down")

    def exec_argv(self, ns: str, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", ns, *argv]

    def close(self) -> None:
        for ns in reversed(self.namespaces):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
