"""Every figure of the project, drawn with OpenCV and written as PNG (no matplotlib).

One module per kind of figure:

* :mod:`.matches`: point and line matches of an image pair side by side.
* :mod:`.line_gt`: ground-truth line labels of a pair (the paper's supplementary Fig. 12).
* :mod:`.reprojection`: inliers of a localized query reprojected with its pose (Fig. 11).
* :mod:`.pr_curves`: precision-recall curves of line matches.
* :mod:`.curves`: training curves from ``metrics.jsonl``.

:mod:`.canvas` holds what they share: colour conversion, the match palette, the side-by-side
layout, text and PNG writing; :mod:`.plot` the axes of the two line plots.
"""
