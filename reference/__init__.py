"""Reference implementation of "High-Quality Face Capture Using Anatomical Muscles".

Bao, Cong, Grabli, Fedkiw, CVPR 2019.  One module per equation group; see README.md for the map.
Units: centimetres for lengths (as the ICT face model), radians for angles.
"""

__version__ = "0.1.0"
