"""The evaluation: the paper's experiments (`experiments`), their runner and `tcsm eval` (`cli`),
its units on a Ray cluster (`cluster`), the results database (`results`), statistics and the
report (`stats`, `report`), and the map measured against the simulator's truth (`fidelity`). It
may import the simulator and the navigator.
"""
