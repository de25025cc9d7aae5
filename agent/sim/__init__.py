"""The simulator: scenes (`scene`, named by a SCENE spec in `scene_spec`), the procedural generator,
the ProcTHOR loader, the z-buffer renderer, the simulator itself (`simulator`: camera, navigation
grid, bodies' moves), segmentation noise, ObjectNav episodes, scene changes between tasks, and
`tcsm sim` (`cli`). It imports neither the navigator (`tcsm.agent.nav`) nor the evaluation
(`tcsm.agent.eval`).
"""
