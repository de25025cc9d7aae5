"""The simulator, the ObjectNav agent and the evaluation harness (docs/ARCHITECTURE.md "Layout"):
three subpackages, each importing only those before it, `sim` <- `nav` <- `eval`:

- `tcsm.agent.sim`: the simulator and `tcsm sim`;
- `tcsm.agent.nav`: the navigator and `tcsm agent`, `tcsm demo`;
- `tcsm.agent.eval`: the evaluation and `tcsm eval`.

The agent keeps no map of its own: everything it knows across tasks comes from a tcsm server,
through `tcsm.client`; it never imports `tcsm.server`.
"""
