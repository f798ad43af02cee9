"""The differentiable renderer: SH light, camera, z-buffer, image derivatives, Gaussian pyramid."""

import math

import numpy as np
import pytest

from reference import face, render, rig
from reference import gradcheck as gc
from reference import pyramid as pyramid_module

# -- spherical harmonics --------------------------------------------------------------------


def test_sh_basis_is_orthonormal():
    omega, weights = render.sphere_quadrature(40, 80)
    Y = render.sh_basis(omega)
    gram = Y.T @ (weights[:, None] * Y)
    assert np.abs(gram - np.eye(9)).max() < 1e-12


def test_sh_basis_derivative_by_finite_differences():
    rng = np.random.default_rng(0)
    n = rng.standard_normal((4, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for f, df in [(render.sh_basis, render.sh_basis_derivative),
                  (render.irradiance_basis, render.irradiance_basis_derivative)]:
        for v in n:
            res = gc.check_jacobian(lambda u: f(u[None]), df(v[None])[0], v, tol=1e-8)
            assert res.ok, str(res)


def test_irradiance_matches_integration_over_the_sphere():
    """E(n) = int L(w) max(n.w, 0) dw for a random light of bands l <= 2 (exact in 9 terms)."""
    rng = np.random.default_rng(1)
    gamma = rng.standard_normal((9, 3)) * [[1.0]] + np.array([[3.0, 3.0, 3.0]] + [[0.0] * 3] * 8)
    omega, weights = render.sphere_quadrature(300, 600)
    L = render.sh_basis(omega) @ gamma  # (Q, 3)
    normals = rng.standard_normal((6, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    cosine = np.maximum(normals @ omega.T, 0.0)  # (6, Q)
    numeric = cosine @ (weights[:, None] * L)
    closed = render.irradiance(normals, gamma)
    assert np.abs(numeric - closed).max() < 2e-4 * np.abs(closed).max()
    # and the projection of a light given as a function recovers its coefficients
    assert np.abs(render.project_light(lambda w: render.sh_basis(w) @ gamma) - gamma).max() < 1e-10


def test_uniform_light_on_a_white_surface_gives_colour_one():
    gamma = np.zeros((9, 3))
    gamma[0] = 1.0 / render.SH_CONSTANTS[0]  # L(w) = 1 everywhere
    n = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, -0.6, 0.8]])
    assert np.allclose(render.irradiance(n, gamma), math.pi)
    assert np.allclose(render.irradiance_basis(n) @ gamma, 1.0)


def test_a_clamped_cosine_light_is_close_to_its_nine_terms():
    """A directional 'sky' has bands beyond 2; its irradiance from 9 terms is within the few
    percent Ramamoorthi and Hanrahan report."""
    l = np.array([0.0, 0.6, 0.8])
    radiance = lambda w: np.maximum(w @ l, 0.0)
    gamma = render.project_light(radiance)
    omega, weights = render.sphere_quadrature(200, 400)
    normals = np.array([l, [0, 0, 1.0], [1.0, 0, 0], -l])
    numeric = np.maximum(normals @ omega.T, 0) @ (weights * radiance(omega))
    closed = render.irradiance(normals, gamma)[:, 0]
    assert np.abs(numeric - closed).max() < 0.03 * numeric.max()


# -- camera -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene(tiny):
    camera = render.Camera.facing(tiny.neutral, 96, 72)
    renderer = render.Renderer(camera, tiny.triangles, len(tiny.neutral), background=(0.1, 0.1, 0.12))
    return renderer, tiny.neutral, tiny.albedo, render.default_light()


def test_camera_projection_and_rays_agree(scene):
    renderer, x, _, _ = scene
    cam = renderer.camera
    uv, Z = cam.project(x)
    assert np.all(Z > 0)
    centre = 0.5 * (x.min(0) + x.max(0))
    assert np.allclose(cam.project(centre[None])[0], [[cam.cx, cam.cy]])
    # a point on the ray through a pixel centre projects to that centre
    rows, cols = np.array([3, 40, 71]), np.array([0, 50, 95])
    points = (cam.rays(rows, cols) * 7.0 - cam.t) @ cam.R  # x = R^T (X_c - t)
    assert np.allclose(cam.project(points)[0], np.stack([cols + 0.5, rows + 0.5], 1))
    # up in the world is up in the image (smaller row)
    assert cam.project(centre[None] + [0, 1, 0])[0][0, 1] < cam.cy
    for v in x[:5]:
        res = gc.check_jacobian(lambda p: cam.project(p[None])[0], cam.projection_jacobian(v[None])[0], v, tol=1e-8)
        assert res.ok, str(res)


def test_camera_rejects_bad_parameters():
    with pytest.raises(ValueError, match="proper rotation"):
        render.Camera(100, 100, 5, 5, np.diag([1.0, 1.0, -1.0]), np.zeros(3), 10, 10)
    with pytest.raises(ValueError, match="parallel"):
        render.Camera.look_at((0, 0, 10), (0, 0, 0), up=(0, 0, 1))


# -- rasterisation ----------------------------------------------------------------------------


def test_depth_buffer_matches_trimesh_ray_casting(scene):
    import trimesh

    renderer, x, _, _ = scene
    cam = renderer.camera
    raster = render.rasterise(cam, x, renderer.triangles)
    H, W = renderer.shape
    rows, cols = np.divmod(np.arange(H * W), W)
    r = cam.rays(rows, cols)  # camera space, z = 1
    directions = r @ cam.R  # world
    norms = np.linalg.norm(directions, axis=1)
    mesh = trimesh.Trimesh(x, renderer.triangles, process=False)
    locations, index_ray, _ = mesh.ray.intersects_location(
        np.repeat(cam.centre[None], H * W, 0), directions / norms[:, None], multiple_hits=True)
    # nearest hit per ray, as camera depth Z = distance * (r_z / |r|)
    distance = np.linalg.norm(locations - cam.centre, axis=1)
    nearest = np.full(H * W, np.inf)
    np.minimum.at(nearest, index_ray, distance)
    Z_trimesh = nearest / norms
    cover = raster.covered.reshape(-1)
    hit = np.isfinite(Z_trimesh)
    assert cover.sum() > 1500  # the face fills a good part of the image: not a vacuous check
    both = cover & hit
    assert (cover != hit).sum() <= 0.01 * cover.sum()  # masks agree except for edge-grazing rays
    assert np.abs(raster.depth.reshape(-1)[both] - Z_trimesh[both]).max() < 1e-9
    # barycentrics reproduce the hit point
    f = raster.triangle.reshape(-1)[both]
    mu = raster.bary.reshape(-1, 3)[both]
    point = np.einsum("pi,pid->pd", mu, x[renderer.triangles[f]])
    expect = cam.centre + (directions / norms[:, None])[both] * nearest[both, None]
    assert np.abs(point - expect).max() < 1e-9
    assert np.all(mu >= -1e-12) and np.allclose(mu.sum(1), 1)


def test_nearer_triangle_wins_and_blocks_agree(scene):
    renderer, x, _, _ = scene
    cam = renderer.camera
    a = render.rasterise(cam, x, renderer.triangles)
    b = render.rasterise(cam, x, renderer.triangles, max_fragments=500)  # many small blocks
    assert np.array_equal(a.triangle, b.triangle) and np.allclose(a.depth, b.depth)
    # a copy of the face moved towards the camera hides the original everywhere it covers
    tri2 = np.vstack([renderer.triangles, renderer.triangles + len(x)])
    x2 = np.vstack([x, x + 2.0 * (cam.centre - x.mean(0)) / np.linalg.norm(cam.centre - x.mean(0))])
    c = render.rasterise(cam, x2, tri2)
    assert c.covered.sum() > 1500
    assert np.all(c.triangle[c.covered] >= len(renderer.triangles))


def test_bad_input_is_named(scene):
    renderer, x, albedo, gamma = scene
    with pytest.raises(ValueError, match="vertex positions x: expected shape"):
        renderer.render(x[:-1], albedo, gamma)
    with pytest.raises(ValueError, match="SH light gamma"):
        renderer.render(x, albedo, gamma[:4])
    with pytest.raises(ValueError, match="finite"):
        render.rasterise(renderer.camera, np.full_like(x, np.nan), renderer.triangles)
    with pytest.raises(ValueError, match="triangle indices"):
        render.Renderer(renderer.camera, renderer.triangles + 1000, len(x))


# -- derivatives --------------------------------------------------------------------------------


def _fixed_visibility_check(renderer, rendering, fn, J, direction, eps=1e-6):
    """Central differences of the image along ``direction`` on interior pixels, asserting that
    no pixel changed triangle; returns the relative error of ``J direction``."""
    rp, rm = fn(eps * direction), fn(-eps * direction)
    for other in (rp, rm):
        assert np.array_equal(other.raster.triangle, rendering.raster.triangle), "visibility changed"
    fd = ((rp.image - rm.image) / (2 * eps)).reshape(-1)
    interior = np.repeat((rendering.covered & ~rendering.boundary).reshape(-1), 3)
    assert interior.sum() > 3000
    analytic = J @ direction.reshape(-1)
    assert np.abs(fd[interior]).max() > 1e-2  # the image does change
    return np.abs(fd - analytic)[interior].max() / np.abs(fd[interior]).max()


def test_image_derivative_in_vertex_positions(scene):
    renderer, x, albedo, gamma = scene
    r = renderer.render(x, albedo, gamma)
    J = renderer.jacobians(r, wrt=("x",))["x"]
    assert J.shape == (renderer.size, 3 * len(x))
    rng = np.random.default_rng(2)
    fn = lambda dx: renderer.render(x + dx, albedo, gamma)
    for _ in range(3):
        d = rng.standard_normal(x.shape)
        assert _fixed_visibility_check(renderer, r, fn, J, d) < 1e-6
    # the check can fail: without the normals' part of the derivative it does
    pixels = renderer._active_pixels(r)
    C = renderer._pixel_rows(r, pixels)
    no_normals = render._place_rows(C[:, :3 * len(x)].tocsr(), pixels, renderer.size)
    assert _fixed_visibility_check(renderer, r, fn, no_normals, rng.standard_normal(x.shape)) > 1e-2


def test_light_and_albedo_derivatives_are_exact(scene):
    renderer, x, albedo, gamma = scene
    r = renderer.render(x, albedo, gamma)
    J = renderer.jacobians(r, wrt=("albedo", "gamma"))
    rng = np.random.default_rng(3)
    dg = rng.standard_normal((9, 3))
    dc = rng.standard_normal(albedo.shape)
    change_g = renderer.render(x, albedo, gamma + dg).image - r.image
    change_c = renderer.render(x, albedo + dc, gamma).image - r.image
    assert np.abs(change_g).max() > 0.1 and np.abs(change_c).max() > 0.1
    assert np.abs(J["gamma"] @ dg.reshape(-1) - change_g.reshape(-1)).max() < 1e-12
    assert np.abs(J["albedo"] @ dc.reshape(-1) - change_c.reshape(-1)).max() < 1e-12


def test_boundary_approximation_predicts_image_moments(scene):
    """Moving the face sideways, down and towards the camera changes the image mostly at the
    silhouette; the OpenDR-style edge term predicts the image's first moments to a few percent
    (differences over 2-pixel steps), while the fixed-visibility rows alone are far off."""
    renderer, x, albedo, gamma = scene
    cam = renderer.camera
    r = renderer.render(x, albedo, gamma)
    J = renderer.jacobians(r, wrt=("x",))["x"]
    interior_only = J.multiply(np.repeat((~r.boundary).reshape(-1), 3)[:, None]).tocsr()
    assert r.boundary.sum() > 100
    H, W = renderer.shape
    col = np.broadcast_to(np.arange(W)[None, :, None], (H, W, 3)).reshape(-1)
    row = np.broadcast_to(np.arange(H)[:, None, None], (H, W, 3)).reshape(-1)
    step = 2.0 * cam.t[2] / cam.fx  # two pixels at the face's depth
    for direction, weight in [((1, 0, 0), col), ((0, 1, 0), row), ((0, 0, 1), np.ones_like(col))]:
        d = np.broadcast_to(np.array(direction, float), x.shape)
        fd = weight @ ((renderer.render(x + step * d, albedo, gamma).image
                        - renderer.render(x - step * d, albedo, gamma).image) / (2 * step)).reshape(-1)
        predicted = weight @ (J @ d.reshape(-1))
        assert abs(predicted - fd) < 0.1 * abs(fd), (direction, predicted, fd)
        assert abs(weight @ (interior_only @ d.reshape(-1)) - fd) > 0.2 * abs(fd)


def test_edge_modes(scene):
    """edges=False: only covered pixels have rows, exact there; "background": the edge rows only
    on the uncovered side, the covered rows equal the fixed-visibility ones."""
    renderer, x, albedo, gamma = scene
    r = renderer.render(x, albedo, gamma)
    full = renderer.jacobians(r, wrt=("x",), edges=True)["x"]
    none = renderer.jacobians(r, wrt=("x",), edges=False)["x"]
    bg = renderer.jacobians(r, wrt=("x",), edges="background")["x"]
    rows = lambda mask: np.repeat(mask.reshape(-1), 3)
    covered, outside = rows(r.covered), rows(r.boundary & ~r.covered)
    assert outside.sum() > 50
    assert none[~covered].nnz == 0
    assert abs(bg[covered] - none[covered]).max() == 0
    assert abs(bg[outside] - full[outside]).max() == 0 and full[outside].nnz > 0
    with pytest.raises(ValueError, match="edges must be"):
        renderer.jacobians(r, wrt=("x",), edges="sometimes")


def test_apply_jacobian_equals_the_sparse_product(scene):
    renderer, x, albedo, gamma = scene
    r = renderer.render(x, albedo, gamma)
    J = renderer.jacobians(r, wrt=("x",))["x"]
    dx_dw = np.random.default_rng(4).standard_normal((3 * len(x), 7))
    applied = renderer.apply_jacobian(r, dx_dw)
    assert np.abs(applied.toarray() - J @ dx_dw).max() < 1e-10
    with pytest.raises(ValueError, match="dx/dw must have shape"):
        renderer.apply_jacobian(r, dx_dw[1:])


def test_image_derivative_through_the_rig(tiny, scene):
    """The whole chain w -> x(w) -> image against central differences of renders."""
    renderer, _, albedo, gamma = scene
    bf = face.BlendshapeFace(rig.Rig.from_model(tiny))
    w = np.zeros(bf.n_controls)
    w[bf.names.index("AU12_L")] = 0.5
    w[bf.names.index("AU26")] = 0.3
    w[-6] = 0.05
    r = renderer.render(bf.evaluate(w), albedo, gamma)
    J = renderer.apply_jacobian(r, bf.jacobian(w)).toarray()
    eps = 1e-6
    interior = np.repeat((r.covered & ~r.boundary).reshape(-1), 3)
    for k in [bf.names.index("AU12_L"), bf.names.index("AU1"), bf.n_controls - 6, bf.n_controls - 2]:
        dw = np.zeros_like(w)
        dw[k] = eps
        rp = renderer.render(bf.evaluate(w + dw), albedo, gamma)
        rm = renderer.render(bf.evaluate(w - dw), albedo, gamma)
        assert np.array_equal(rp.raster.triangle, r.raster.triangle)
        fd = ((rp.image - rm.image) / (2 * eps)).reshape(-1)
        assert np.abs(fd[interior]).max() > 1e-3
        assert np.abs(fd - J[:, k])[interior].max() < 1e-6 * max(np.abs(fd[interior]).max(), 1)


# -- pyramid ------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(54, 72), (53, 71), (17, 9)])
def test_pyramid_equals_scikit_image(shape):
    from skimage.transform import pyramid_gaussian

    image = np.random.default_rng(5).random(shape + (3,))
    pyramid = pyramid_module.GaussianPyramid(*shape, levels=3)
    ours = pyramid.apply(image)
    theirs = list(pyramid_gaussian(image, max_layer=2, downscale=2, channel_axis=-1))
    assert len(ours) == len(theirs) == 3
    for a, b in zip(ours, theirs):
        assert a.shape == b.shape
        assert np.abs(a - b).max() < 1e-12


def test_pyramid_of_jacobian_columns_and_its_adjoint():
    H, W, n = 20, 27, 4
    rng = np.random.default_rng(6)
    pyramid = pyramid_module.GaussianPyramid(H, W)
    J = rng.standard_normal((3 * H * W, n))
    columns = pyramid.stack_columns(pyramid.apply_columns(J))
    one_by_one = np.stack([pyramid.stack(pyramid.apply(J[:, k].reshape(H, W, 3))) for k in range(n)], 1)
    assert np.abs(columns - one_by_one).max() < 1e-12
    # <G I, r> = <I, G^T r>
    image = rng.standard_normal(3 * H * W)
    r = rng.standard_normal(columns.shape[0])
    lhs = pyramid.stack(pyramid.apply(image.reshape(H, W, 3))) @ r
    assert abs(lhs - image @ pyramid.transpose_stack(r)) < 1e-10 * abs(lhs)
    with pytest.raises(ValueError, match="must be 20 x 27"):
        pyramid.apply(np.zeros((10, 10, 3)))
