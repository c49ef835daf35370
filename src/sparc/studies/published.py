"""Published numbers the studies print beside their own: the paper's Table I and the SPARC authors' benchmark."""

from __future__ import annotations

__all__ = ["AUTHORS_TABLE", "PAPER_TABLE"]

#: Table I of the paper: (absolute %, relative %) per controller.
PAPER_TABLE = {("sparc", 0.15): (1.62, 14.46), ("sparc", 0.25): (1.96, 17.50), ("sparc", 0.5): (4.21, 37.59),
               ("vanilla_cbf", None): (10.80, 96.43), ("reference", None): (11.20, 100.00)}

#: The SPARC authors' released results (1000 episodes each): pedestrians -> collision % of
#: Random (15 m/s), SPARC alpha 0.15 / 0.25 / 0.5, no conformal (alpha 1), and SPARC 0.15's mean speed.
AUTHORS_TABLE = {1: (17.4, 2.3, 2.4, 3.0, 3.8, 10.51), 3: (42.1, 7.6, 8.5, 9.5, 17.4, 7.05),
                 5: (62.1, 8.9, 10.7, 13.1, 23.7, 5.50), 7: (74.9, 6.0, 8.5, 12.2, 25.3, 4.77),
                 9: (82.3, 4.3, 6.3, 9.9, 25.3, 4.47)}
