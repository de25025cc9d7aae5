"""The navigator: perception and body interfaces (`body`), reasoners, value maps, BLOS and A*
(`planning`), the ObjectNav agent (`navigator`), an episode run in the simulator (`runner`), the
camera tour (`tour`), and `tcsm agent` / `tcsm demo` (`cli`). It may import the simulator
(`tcsm.agent.sim`), never the evaluation (`tcsm.agent.eval`).
"""
