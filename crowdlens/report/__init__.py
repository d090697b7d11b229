"""The reproduction report: the paper's Tables I–III and Figs. 3–5 with our numbers beside the published ones.

``load`` reads a run directory, ``tables`` (Tables I–II), ``fig3``, ``tradeoff`` (Figs. 4–5) and
``table3`` lay out one result each, ``provenance`` the commands and hashes, and ``build``
writes the Markdown with its figures. The protocol and the paper's numbers come from
``crowdlens.protocol``.
"""
