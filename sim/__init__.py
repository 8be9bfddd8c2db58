"""PyBullet at the edge of the project: the simulated world (:mod:`sim.world`, :mod:`sim.robot`),
rendered cameras (:mod:`sim.render`), rig and target motions (:mod:`sim.rig_motion`,
:mod:`sim.target_motion`) and the plant that puts them behind the library's plant protocol
(:mod:`sim.plant`). Importing ``sim`` imports nothing; its modules import pybullet.
"""
