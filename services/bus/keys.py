"""Key expressions, namespaced per run (``cdc/<run_id>/...``) so runs never cross-talk."""
from __future__ import annotations

import re

_RUN_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


class Keys:
    def __init__(self, run_id: str):
        if not _RUN_ID.match(run_id):
            raise ValueError(f"run_id: must be 1-64 characters of [A-Za-z0-9_-], got {run_id!r}")
        self.run_id = run_id
        self.root = f"cdc/{run_id}"

    def obs(self, edge: int) -> str:
        return f"{self.root}/obs/{edge}"

    def dl(self, edge: int) -> str:
        return f"{self.root}/dl/{edge}"

    @property
    def state(self) -> str:
        return f"{self.root}/state"

    @property
    def goals(self) -> str:
        """The task manager's current goals (world -> cloud): no positions, by construction."""
        return f"{self.root}/goals"

    @property
    def grants(self) -> str:
        return f"{self.root}/grants"

    def ulb(self, edge: int) -> str:
        return f"{self.root}/ul/{edge}"

    @property
    def ulb_all(self) -> str:
        return f"{self.root}/ul/*"

    @property
    def ulrx(self) -> str:
        return f"{self.root}/ulrx"

    @property
    def dltx(self) -> str:
        return f"{self.root}/dltx"

    def intent(self, edge: int) -> str:
        return f"{self.root}/intent/{edge}"

    @property
    def intent_all(self) -> str:
        return f"{self.root}/intent/*"

    def final_ack(self, source: str) -> str:
        """The launcher's receipt of process ``source``'s final report (``edge/3``, ``channel``, ...)."""
        return f"{self.root}/ack/{source}"

    def d2d(self, edge: int) -> str:
        """Edge ``edge``'s d2d inbox: FOV peers' hidden states sent to it by the other edges."""
        return f"{self.root}/d2d/{edge}"

    @property
    def metrics(self) -> str:
        return f"{self.root}/metrics"

    @property
    def control(self) -> str:
        return f"{self.root}/control"

    def alive(self, role: str) -> str:
        return f"{self.root}/alive/{role}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"


def edge_partition(num_agents: int, processes: int) -> list[range]:
    """Agents split evenly (contiguous ids) over edge processes: the launch profile's default."""
    base, extra = divmod(num_agents, processes)
    out, start = [], 0
    for k in range(processes):
        n = base + (1 if k < extra else 0)
        out.append(range(start, start + n))
        start += n
    return out


def parse_agent_range(spec: str) -> range:
    """``"0-15"`` -> range(0, 16); ``"7"`` -> range(7, 8)."""
    try:
        if "-" in spec:
            a, b = spec.split("-", 1)
            r = range(int(a), int(b) + 1)
        else:
            r = range(int(spec), int(spec) + 1)
    except ValueError:
        raise ValueError(f"--agents: expected A-B or A, got {spec!r}") from None
    if len(r) == 0 or r.start < 0:
        raise ValueError(f"--agents: empty or negative range {spec!r}")
    return r
