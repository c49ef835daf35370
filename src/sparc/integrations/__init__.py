"""Simulators SPARC did not write, through their own APIs (optional extras).

:mod:`sparc.integrations.sumo`: Eclipse SUMO's pedestrians at an unsignalised crossing
(``pip install -e ".[sumo]"``).
"""
