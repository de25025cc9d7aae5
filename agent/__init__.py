"""The simulator, the ObjectNav agent and the evaluation harness (`tcsm sim`, `tcsm agent`,
`tcsm demo`, `tcsm eval`); README's "Layout" names what each part holds.
"""
