"""The paper's experimental protocol (§V) in one home: the cells to evaluate and the published numbers.

``crowdlens.protocol.cells`` lists the evaluation cells (method spec, encoder, scenario, crowd
size) of Tables I–II and Figs. 3–5 and of the quickstart; ``crowdlens.protocol.paper`` holds the
paper's numbers and labels. The pipeline evaluates the cells; the report lays them out and sets
the published numbers beside ours.
"""
