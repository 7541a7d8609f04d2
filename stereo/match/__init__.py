"""The hierarchical matcher of 002 sections 2 to 2.3 and 3, one stage a module.

``pyramid`` (Gaussian pyramids, radiometric normalisation), ``interest``
(interest points spread over cells), ``correlate`` (window sampling through a
homography and normalised cross-correlation), ``bootstrap`` (M_I from tie
points and unconstrained hierarchical matching), ``epipolar`` (epipolar search
with the left-right check), ``dense`` (whole-image epipolar matching on a grid)
and ``pipeline`` (the stages in order, with Q and the constrained M_I).
"""
