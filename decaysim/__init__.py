"""decaysim: simulation and physically based rendering of post-mortem appearance.

Livor mortis, natural mummification and surface weathering on a layered body
(triangle skin over a tetrahedral flesh/bone volume), after Frerichs (2017),
"Computer graphics simulation of organic and inorganic optical and morphological
appearance changes".
"""

__version__ = "0.1.0"
