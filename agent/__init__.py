"""The navigation agent, the simulator and the evaluation harness.

Empty until the simulator and agent issues land; it exists so the distribution's layout is final.
"""
