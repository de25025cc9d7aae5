"""The simulator, the ObjectNav agent and the evaluation harness (`tcsm sim`, `tcsm agent`,
`tcsm demo`, `tcsm eval`; docs/ARCHITECTURE.md "Layout").

The agent keeps no map of its own: everything it knows across tasks comes from a tcsm server,
through `tcsm.client`; it never imports `tcsm.server`.
"""
