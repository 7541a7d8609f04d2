"""The public names of ``stereo.geometry`` that users and the benchmark call."""

import inspect

import stereo.geometry as g

SIGNATURES = {
    "homography_from_matches": ["uv1", "uv2"],
    "fundamental_from_matches": ["uv1", "uv2", "equal_singular_values"],
    "fundamental_from_matches_7pt": ["uv1", "uv2"],
    "fundamental_from_matches_robust": ["uv1", "uv2", "threshold_px", "confidence", "max_iters", "seed"],
    "homography_from_matches_compatible": ["uv1", "uv2", "Q"],
    "cameras_from_fundamental": ["Q"],
    "triangulate": ["P1", "P2", "uv1", "uv2", "method"],
    "absolute_transform_from_gcps": ["cameras", "world_xyz", "image_index", "uv"],
    "transfer_epipolar": ["Q13", "Q23", "uv1", "uv2"],
    "epipolar_distance": ["Q", "uv1", "uv2"],
    "reprojection_error": ["P", "X", "uv"],
}


def test_public_functions_have_the_documented_arguments_and_cite_the_paper():
    for name, args in SIGNATURES.items():
        fn = getattr(g, name)
        params = list(inspect.signature(fn).parameters)
        assert params[: len(args)] == args, name
        doc = inspect.getdoc(fn) or ""
        assert len(doc) > 80, f"{name} has no real docstring"
    for name in ("homography_from_matches", "fundamental_from_matches", "fundamental_from_matches_7pt",
                 "homography_from_matches_compatible", "cameras_from_fundamental", "absolute_transform_from_gcps",
                 "transfer_epipolar", "project", "apply_homography"):
        doc = inspect.getdoc(getattr(g, name))
        assert "000" in doc or "002" in doc, f"{name} does not cite the paper"


THREE_VIEW = {
    "trifocal_from_matches": ["points", "lines"],
    "cameras_from_trifocal": ["T"],
    "transfer_point": ["T", "uv1", "uv2"],
    "transfer_line": ["T", "l2", "l3"],
    "reconstruct_lines": ["P1", "P2", "P3", "l1", "l2", "l3"],
    "six_point_invariant": ["X"],
    "four_line_invariant": ["L"],
    "lines_from_two_views": ["P1", "P2", "l1", "l2"],
    "invariant_distance": ["v1", "v2"],
    "points_from_two_views": ["Q", "uv1", "uv2"],
}


def test_three_view_and_invariant_names():
    for name, args in THREE_VIEW.items():
        params = list(inspect.signature(getattr(g, name)).parameters)
        assert params[: len(args)] == args, name
    assert set(g.__all__) <= set(dir(g))


DEPRECATED = {
    "homography_dlt": "homography_from_matches",
    "homography_compatible": "homography_from_matches_compatible",
    "fundamental_linear": "fundamental_from_matches",
    "fundamental_7pt": "fundamental_from_matches_7pt",
    "fundamental_robust": "fundamental_from_matches_robust",
    "absolute_transform": "absolute_transform_from_gcps",
}


def test_the_names_the_readme_showed_are_aliases_for_one_release():
    for old, new in DEPRECATED.items():
        assert getattr(g, old) is getattr(g, new), old
        assert old in g.__all__ and old in g.__doc__ and new in g.__doc__
