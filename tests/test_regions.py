"""The five blend regions on the reference: partition of unity, smooth bands, landmarks
in the right region, the shipped regions.npz up to date, ``mfm regions``."""
import numpy as np
import pytest

from stages.template.regions import (REGION_NAMES, define_regions, edge_graph, regions_from_arrays,
                            regions_from_reference)


@pytest.fixture(scope="module")
def regions(ref):
    return define_regions(ref)


def edges(ref):
    G = edge_graph(ref.vertices, ref.faces).tocoo()
    keep = G.row < G.col
    return G.row[keep], G.col[keep], G.data[keep]


def test_weights_are_a_partition_of_unity(regions, ref):
    w = regions.weights
    assert regions.names == REGION_NAMES
    assert w.shape == (ref.n_vertices, 5)
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    for k, ids in enumerate(regions.vertex_ids):
        np.testing.assert_array_equal(ids, np.flatnonzero(w[:, k] > 0))
        assert len(ids) > 300
    # the regions overlap (bands), but no region is everything
    n_in = (w > 0).sum(axis=1)
    assert 0.1 < np.mean(n_in > 1) < 0.6
    assert all(len(i) < ref.n_vertices for i in regions.vertex_ids)


def test_landmarks_fall_in_their_region(regions, ref):
    lab = np.argmax(regions.weights[ref.landmarks], axis=1)
    name = np.array(regions.names)[lab]
    assert set(name[36:48]) == {"eyes"}           # eye contours
    assert set(name[17:27]) == {"eyes"}           # brows
    assert set(name[[28, 29, 30, 32, 33, 34]]) == {"nose"}
    assert set(name[60:68]) == {"mouth"}          # inner lips
    assert name[8] == "chin"
    assert set(name[[0, 1, 2, 14, 15, 16]]) == {"rest"}   # jaw sides, temples


def test_weights_fall_off_smoothly_across_bands(regions, ref):
    a, b, L = edges(ref)
    w = regions.weights
    dw = np.abs(w[a] - w[b])                      # (E, 5)
    band = 12.0
    # slope bounded: smoothstep has slope 1.5/(2b) per mm of signed distance, which
    # changes by at most ~2 edge lengths per edge; normalisation at most doubles it
    assert (dw / L[:, None]).max() < 3.0 / band
    # no hard step: an edge never joins a core vertex (w = 1) and an outside one (w = 0)
    for k in range(5):
        assert not np.any(((w[a, k] == 1) & (w[b, k] == 0)) | ((w[a, k] == 0) & (w[b, k] == 1)))
    # a hard partition would fail the same check (the test can fail)
    hard = np.eye(5)[regions.labels]
    assert (np.abs(hard[a] - hard[b]) / L[:, None]).max() > 3.0 / band


def test_shipped_regions_match_the_definition(ref, regions):
    shipped = regions_from_reference(ref)
    assert "region_weights" in ref.extras, "pipeline/data/regions.npz is missing"
    np.testing.assert_allclose(shipped.weights, regions.weights, atol=1e-6)
    again = regions_from_arrays(*(regions.to_arrays()[k] for k in ("region_names",
                                                                      "region_weights")))
    assert [len(i) for i in again.vertex_ids] == [len(i) for i in regions.vertex_ids]


def test_euclidean_variant_and_bad_arguments(ref):
    eu = define_regions(ref, metric="euclidean", band=6.0)
    np.testing.assert_allclose(eu.weights.sum(axis=1), 1.0, atol=1e-12)
    with pytest.raises(ValueError):
        define_regions(ref, metric="manhattan")


def test_mfm_regions_png(tmp_path):
    from click.testing import CliRunner

    from pipeline.cli import cli

    out = tmp_path / "regions.png"
    r = CliRunner().invoke(cli, ["regions", "--png", str(out), "--json"])
    assert r.exit_code == 0, r.output
    assert out.stat().st_size > 20_000 and out.read_bytes()[:4] == b"\x89PNG"
    assert '"eyes"' in r.output
    assert CliRunner().invoke(cli, ["regions", "--help"]).exit_code == 0
