"""Hands as the MuJoCo Menagerie publishes them (assets/hands/menagerie3): tips by body name,
mesh fingertips against MuJoCo C's own hull, welded tip bodies, visual shells, bad tips."""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import SCALE, full_tier

import contactjax as cj
from contactjax.cli import main
from contactjax.hands import Hand, resolve_tip
from contactjax.sim import grasp_contacts, probing_log, tip_point_toward

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")
SCENE = os.path.join(ASSETS, "hands/menagerie3/menagerie3_sphere.xml")
TIPS = "ff_tip,mf_tip,th_tip"  # body names: the tip geoms are unnamed, as in the Menagerie


@pytest.fixture(scope="module")
def hand():
    return Hand.from_mjcf(SCENE, TIPS)


def test_body_names_pick_the_collision_geoms(hand):
    m = hand.model
    kinds = [int(m.geom_type[g]) for g in hand.tip_geoms]
    assert kinds == [
        int(mujoco.mjtGeom.mjGEOM_CAPSULE),
        int(mujoco.mjtGeom.mjGEOM_SPHERE),
        int(mujoco.mjtGeom.mjGEOM_MESH),
    ]
    for g, body in zip(hand.tip_geoms, TIPS.split(",")):
        assert mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) == body
        assert m.geom_group[g] == 3 and m.geom_contype[g] != 0  # not the visual mesh beside it
    assert [type(s).__name__ for s in hand.surfaces] == ["Capsule", "Sphere", "ConvexMesh"]
    by_id = Hand.from_mjcf(SCENE, ",".join(f"#{g}" for g in hand.tip_geoms))
    np.testing.assert_array_equal(by_id.tip_geoms, hand.tip_geoms)
    assert by_id.tip_dofs == hand.tip_dofs
    # a fixed tendon (ff_pip + ff_dip, with an actuator) is not a kinematic coupling; the equalities are
    assert sorted(c.name for c in hand.couplings) == ["mf_coupling", "th_coupling"]


@full_tier("CI names tips by body in test_body_names_pick_the_collision_geoms")
def test_body_names_give_the_same_contacts_as_geom_names():
    """dlr3: the tip bodies f*_distal hold a link capsule (no collisions) and the tip sphere."""
    scene = os.path.join(ASSETS, "scenes/dlr3_sphere.xml")
    by_geom = Hand.from_mjcf(scene, "f1_tip,f2_tip,f3_tip")
    by_body = Hand.from_mjcf(scene, "f1_distal,f2_distal,f3_distal")
    np.testing.assert_array_equal(by_body.tip_geoms, by_geom.tip_geoms)
    q = by_geom.model.key_qpos[0]
    pts, _ = grasp_contacts(by_geom, q)
    log = probing_log(by_geom, q, pts, 12, seed=3)
    sols = []
    for h in (by_geom, by_body):
        P, V = h.log_kinematics(log["qpos"], log["qvel"])
        sols.append(cj.identify(h.surfaces, P, V, keepout=h.keepout))
    assert all(int(s.status) == cj.Status.CONVERGED for s in sols)
    np.testing.assert_array_equal(np.asarray(sols[0].point_local), np.asarray(sols[1].point_local))
    np.testing.assert_allclose(np.asarray(sols[0].point_local), log["true_point_local"], atol=1e-9)


def test_keepout_covers_welded_links_but_not_visual_shells(hand):
    """Menagerie tips are joint-less bodies on the distal link: the link's capsule is rigid with the
    tip and keeps contacts out; mf's visual sphere drawn over its tip is not a link."""
    for i, k in enumerate(hand.keepout):
        assert [p.kind for p in k] == ["capsule"], (i, k)
        assert float(k[0].pos[2]) < -0.01  # behind the tip, on the finger's axis


@pytest.mark.parametrize(
    "dtype", ["float64", pytest.param("float32", marks=full_tier("float32 mesh tips; CI runs float64"))]
)
def test_mesh_tip_recovered_on_mujoco_hull_faces_edges_vertices(hand, dtype):
    """Exact probing logs whose thumb contact is a point MuJoCo C found on the mesh's hull (on a face,
    an edge or a vertex), the other tips at their grasp contacts: identification to 0.02 mm (the
    issue's target is 0.1 mm; the smooth surface lies within 0.004 mm of the hull)."""
    mesh = hand.surfaces[2]
    assert float(mesh.deviation()) < 1e-5
    N, H = np.asarray(mesh.normals, float), np.asarray(mesh.offsets, float)
    q = hand.model.key_qpos[0]
    pts, _ = grasp_contacts(hand, q)
    c = np.asarray(mesh.center, float)
    base = (pts[2] - c) / np.linalg.norm(pts[2] - c)
    rng = np.random.default_rng(7)
    found = {1: [], 2: [], 3: []}
    for _ in range(80):
        dvec = base + 0.5 * rng.normal(size=3)
        p = tip_point_toward(hand, q, 2, dvec)  # MuJoCo C: mj_geomDistance on the mesh's hull
        active = int(np.sum(N @ p - H > -1e-7))  # 1 face plane: a face; 2: an edge; 3+: a vertex
        assert active >= 1  # MuJoCo's point lies on the hull
        found[min(active, 3)].append(p)
    assert all(len(v) >= 2 for v in found.values()), {k: len(v) for k, v in found.items()}
    tips = cj.geometry.cast_surfaces(hand.surfaces, dtype)
    keep = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), hand.keepout)
    per_kind = 2 if SCALE >= 2 else 1  # CI time: one point of each kind (the full tier two)
    for kind, points in found.items():
        for j, p in enumerate(points[:per_kind]):
            P0 = pts.copy()
            P0[2] = p
            log = probing_log(hand, q, P0, 16, seed=10 * kind + j, project=False)
            assert log["max_constraint_error"] < 1e-12
            P, V = hand.log_kinematics(np.asarray(log["qpos"], dtype), np.asarray(log["qvel"], dtype))
            sol = cj.identify(tips, P, V, keepout=keep, max_iter=60)
            err = np.linalg.norm(np.asarray(sol.point_local, float) - P0, axis=1)
            assert int(sol.status) in (cj.Status.CONVERGED, cj.Status.INCONSISTENT), (kind, j, int(sol.status))
            assert err.max() < 2e-5, (kind, j, err)


@full_tier(
    "CI resolves body-name tips in test_body_names_pick_the_collision_geoms, identifies a mesh tip against "
    "MuJoCo's hull in test_mesh_tip_recovered_..., and runs the CLI's identify in test_cli"
)
def test_cli_identify_on_the_menagerie_style_hand(hand, tmp_path, capsys):
    """The CLI with body-name tips on an exact MuJoCo-C probing log at the scene's grasp."""
    q = hand.model.key_qpos[0]
    pts, dist = grasp_contacts(hand, q)
    assert np.all(np.abs(dist) < 1e-6)
    log = probing_log(hand, q, pts, 16, seed=2, project=False)
    np.savez(tmp_path / "log.npz", **{k: v for k, v in log.items() if k != "max_constraint_error"})
    out = tmp_path / "out.npz"
    assert main(["identify", SCENE, str(tmp_path / "log.npz"), "--tips", TIPS, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "error vs log's truth" in text
    r = np.load(out)
    assert list(r["tips"]) == TIPS.split(",") and int(r["status"][0]) == 0
    assert np.max(np.linalg.norm(r["point_local"][0] - pts, axis=1)) < 1e-4


MESH_XML = """<mujoco><asset><mesh name="m" vertex="{v}"/></asset><worldbody>
<body name="a"><joint axis="1 0 0"/><geom name="ta" size="0.01"/></body>
<body name="b" pos="0.1 0 0"><joint axis="1 0 0"/><geom type="mesh" mesh="m"/></body>
<body name="c" pos="0.2 0 0"><joint axis="1 0 0"/><geom size="0.01"/><geom size="0.01" pos="0 0 0.01"/></body>
<body name="d" pos="0.3 0 0"><joint axis="1 0 0"/><geom type="box" size="0.01 0.01 0.01"/>
<geom type="mesh" mesh="m" contype="0" conaffinity="0" group="2"/></body>
<geom name="floor" type="plane" size="1 1 1"/>
<body name="e" pos="0.4 0 0"><joint axis="1 0 0"/><geom size="0.01" contype="0" conaffinity="0" group="2"/></body>
</worldbody></mujoco>"""


def _star(dent):
    """A convex octahedron-like cloud whose +z apex is pushed in by ``dent`` (metres)."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(60, 3))
    v = 0.01 * d / np.linalg.norm(d, axis=1, keepdims=True)
    v = np.vstack([v, [[0, 0, 0.0102 - dent]]])
    return " ".join(f"{x:.6f}" for x in v.ravel())


@pytest.mark.parametrize(
    "tips,dent,match",
    [
        ("ta,c", 0.0, "body 'c' has 2 collision geoms of a tip type: #3 sphere"),
        ("ta,e", 0.0, "body 'e' has no collision geom of a tip type"),
        ("ta,b", 0.0, None),
        ("ta,b", 0.004, "is not convex enough: a vertex lies"),
        ("ta,floor", 0.0, "is a plane; it must be a sphere, ellipsoid, capsule, cylinder, box or mesh"),
        ("ta,zz", 0.0, "no geom or body named 'zz'"),
    ],
)
def test_bad_tips(tips, dent, match):
    m = mujoco.MjModel.from_xml_string(MESH_XML.format(v=_star(dent)))
    if match is None:
        h = Hand.from_mjcf(m, tips)
        assert type(h.surfaces[1]).__name__ == "ConvexMesh" and h.notes == ()
        return
    with pytest.raises(ValueError, match=match):
        Hand.from_mjcf(m, tips, strict_mesh=True)


def test_concave_mesh_tip_is_its_hull_with_a_note():
    """Without strict_mesh a dented mesh is used as its convex hull (what MuJoCo collides with):
    the surface is the undented mesh's, and one note gives the dent's depth."""
    dented = Hand.from_mjcf(mujoco.MjModel.from_xml_string(MESH_XML.format(v=_star(0.004))), "ta,b")
    whole = Hand.from_mjcf(mujoco.MjModel.from_xml_string(MESH_XML.format(v=_star(0.0))), "ta,b")
    assert len(dented.notes) == 1 and whole.notes == ()
    assert "'b' (mesh geom #2 (unnamed)) is not convex: its deepest dent lies 2.95 mm" in dented.notes[0], dented.notes
    # the dented apex is inside the hull: the hull has the other 60 vertices, as the undented cloud less its apex
    d, w = dented.surfaces[1], whole.surfaces[1]
    assert d.vertices.shape[0] == 60 and w.vertices.shape[0] == 61
    assert float(d.g(jnp.asarray([0.0, 0.0, 0.0102 - 0.004]))) < -1e-3  # the dent's vertex lies well inside


def test_box_and_cylinder_tips_by_body_name():
    """A body whose only collision geom is a box is a box tip (six faces, the smooth hull route); a
    body with a mesh tip beside collision boxes picks the mesh."""
    m = mujoco.MjModel.from_xml_string(MESH_XML.format(v=_star(0.0)))
    h = Hand.from_mjcf(m, "ta,d")
    assert int(m.geom_type[h.tip_geoms[1]]) == int(mujoco.mjtGeom.mjGEOM_BOX)
    box = h.surfaces[1]
    assert box.normals.shape == (6, 3) and float(box.deviation()) < 2 * cj.geometry.MESH_ROUNDING * np.sqrt(3) * 0.01
    # every point of the smooth surface lies within the rounding inside the box, on a face exactly
    pts = np.asarray(jax.vmap(box.project)(jnp.asarray(np.random.default_rng(0).normal(size=(200, 3)))))
    inf = np.max(np.abs(pts), axis=1)
    assert np.all(inf <= 0.01 + 1e-12) and np.all(inf > 0.01 - 1e-5)
    assert np.abs(np.asarray(box.project(jnp.asarray([0.0, 0.0, 1.0])))[2] - 0.01) < 1e-12


def test_resolve_tip_prefers_geom_names():
    m = mujoco.MjModel.from_xml_string(MESH_XML.format(v=_star(0.0)))
    assert resolve_tip(m, "ta") == 1 and resolve_tip(m, "a") == 1 and resolve_tip(m, "#2") == 2  # #0: the floor


@pytest.mark.parametrize(
    "tips,dent,needle",
    [
        ("ta,e", 0.0, "body 'e' has no collision geom of a tip type"),
        ("ta,b --strict-mesh", 0.004, "is not convex enough"),
        ("ta,c", 0.0, "name one (a geom name or #K)"),
    ],
)
def test_cli_bad_tips_are_one_line(tmp_path, capsys, tips, dent, needle):
    xml = tmp_path / "hand.xml"
    xml.write_text(MESH_XML.format(v=_star(dent)))
    np.savez(tmp_path / "log.npz", qpos=np.zeros((8, 5)), qvel=np.zeros((8, 5)))
    out = tmp_path / "out.npz"
    tips, *flags = tips.split()
    rc = main(["identify", str(xml), str(tmp_path / "log.npz"), "--tips", tips, "--out", str(out), *flags])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_cylinder_tip_hugs_the_cylinder():
    """A cylinder tip is a CYLINDER_SIDES-gon prism whose radial distance straddles the radius: the
    smooth surface lies within r (1 - cos(pi/N)) / (1 + cos(pi/N)) plus the rounding of it."""
    from contactjax.hands import CYLINDER_SIDES

    xml = MESH_XML.format(v=_star(0.0)).replace('type="box" size="0.01 0.01 0.01"', 'type="cylinder" size="0.01 0.008"')
    h = Hand.from_mjcf(mujoco.MjModel.from_xml_string(xml), "ta,d")
    cyl = h.surfaces[1]
    assert cyl.normals.shape == (CYLINDER_SIDES + 2, 3)
    c = np.cos(np.pi / CYLINDER_SIDES)
    tol = 0.01 * (1 - c) / (1 + c) + float(cyl.deviation())
    d = np.random.default_rng(1).normal(size=(400, 3))
    p = np.asarray(jax.vmap(cyl.project)(jnp.asarray(d)))
    side = np.abs(p[:, 2]) < 0.008 - 1e-3  # away from the rims: on the side
    assert side.sum() > 100 and np.all(np.abs(np.hypot(p[side, 0], p[side, 1]) - 0.01) <= tol + 1e-12)
    cap = np.hypot(p[:, 0], p[:, 1]) < 0.01 - 1e-3
    assert np.all(np.abs(np.abs(p[cap, 2]) - 0.008) < 1e-9)


def _flat_tip_hand(tmp_path):
    """menagerie3 with a box middle tip and a cylinder thumb tip (the rest as shipped)."""
    base = os.path.join(ASSETS, "hands/menagerie3")
    xml = open(os.path.join(base, "menagerie3.xml")).read()
    xml = xml.replace('meshdir="assets"', f'meshdir="{os.path.join(base, "assets")}"')
    xml = xml.replace('type="sphere" size="0.012"/>', 'type="box" size="0.008 0.01 0.012"/>')
    xml = xml.replace('type="mesh" mesh="tip_pad"/>', 'type="cylinder" size="0.01 0.008"/>')
    (tmp_path / "menagerie3.xml").write_text(xml)
    (tmp_path / "scene.xml").write_text(open(SCENE).read())
    return Hand.from_mjcf(str(tmp_path / "scene.xml"), TIPS)


def _flat_feature(kind, p):
    """1: a face (the cylinder's side), 2: an edge (a cap), 3: a corner (a rim) of MuJoCo's point."""
    if kind == "box":
        return int(np.sum(np.abs(np.abs(p) - np.array([0.008, 0.01, 0.012])) < 1e-9))
    rim, cap = abs(np.hypot(p[0], p[1]) - 0.01) < 1e-9, abs(abs(p[2]) - 0.008) < 1e-9
    return 3 if rim and cap else 2 if cap else 1 if rim else 0


@full_tier(
    "CI checks the box and cylinder hulls (test_box_and_cylinder_tips_by_body_name, test_cylinder_tip_hugs_...), "
    "and identifies the same smooth-hull route on MuJoCo's mesh hull (test_mesh_tip_recovered_...)"
)
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_box_and_cylinder_tips_recovered_on_mujoco_contacts(tmp_path, dtype):
    """Exact probing logs whose box (cylinder) tip's contact is MuJoCo C's nearest point to the object
    on a face, an edge or a corner (the side, a cap or a rim): every contact within 0.05 mm (the
    issue's target; the smooth surface rounds the edges by 0.05 % of the size)."""
    hand = _flat_tip_hand(tmp_path)
    assert [type(s).__name__ for s in hand.surfaces] == ["Capsule", "ConvexMesh", "ConvexMesh"]
    q = hand.model.key_qpos[0]
    pts, _ = grasp_contacts(hand, q)
    tips = cj.geometry.cast_surfaces(hand.surfaces, dtype)
    keep = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), hand.keepout)
    rng = np.random.default_rng(7)
    for ti, kind in ((1, "box"), (2, "cylinder")):
        c = np.asarray(hand.surfaces[ti].center, float)
        base = (pts[ti] - c) / np.linalg.norm(pts[ti] - c)
        found = {1: [], 2: [], 3: []}
        for _ in range(200):
            p = tip_point_toward(hand, q, ti, base + 0.8 * rng.normal(size=3))
            f = _flat_feature(kind, p)
            assert f >= 1, (kind, p)  # MuJoCo's point lies on the primitive
            found[f].append(p)
        assert all(len(v) >= 2 for v in found.values()), (kind, {k: len(v) for k, v in found.items()})
        for f, points in found.items():
            for j, p in enumerate(points[:2]):
                P0 = pts.copy()
                P0[ti] = p
                log = probing_log(hand, q, P0, 16, seed=10 * f + j, project=False)
                P, V = hand.log_kinematics(np.asarray(log["qpos"], dtype), np.asarray(log["qvel"], dtype))
                sol = cj.identify(tips, P, V, keepout=keep, max_iter=60)
                err = np.linalg.norm(np.asarray(sol.point_local, float) - P0, axis=1)
                assert int(sol.status) in (cj.Status.CONVERGED, cj.Status.INCONSISTENT), (kind, f, j, int(sol.status))
                assert err.max() < 5e-5, (kind, f, j, err)


HAND_FILE = os.path.join(ASSETS, "hands/menagerie3/menagerie3.xml")


@pytest.mark.parametrize("obj", ["sphere:0.03", "box:0.02,0.025,0.03"])
def test_grasp_writes_a_scene_whose_key_0_touches_every_tip(tmp_path, capsys, obj):
    """`contactjax grasp` on a hand file without object or keyframe: the written scene includes the
    hand by reference (the file untouched), loads from another folder, and in keyframe 0 every named
    tip touches the object in MuJoCo C, with no other hand geom inside it."""
    import hashlib

    before = hashlib.sha256(open(HAND_FILE, "rb").read()).hexdigest()
    out = tmp_path / "sub" / "scene_grasp.xml"
    out.parent.mkdir()
    assert main(["grasp", HAND_FILE, "--tips", TIPS, "--object", obj, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "touches at" in text and "note:" not in text, text
    assert hashlib.sha256(open(HAND_FILE, "rb").read()).hexdigest() == before
    xml = out.read_text()
    assert "<include file=" in xml and "menagerie3.xml" in xml and '<body name="palm"' not in xml
    h = Hand.from_mjcf(str(out), TIPS)
    m = h.model
    assert mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_KEY, 0) == "grasp"
    pts, dist = grasp_contacts(h, m.key_qpos[0])
    assert np.all(np.abs(dist) < 1e-6), dist
    d = mujoco.MjData(m)
    d.qpos[:] = m.key_qpos[0]
    mujoco.mj_forward(m, d)
    obj_g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object")
    ft = np.zeros(6)
    for g in range(m.ngeom):
        if g != obj_g and g not in set(h.tip_geoms.tolist()) and (m.geom_contype[g] or m.geom_conaffinity[g]):
            assert mujoco.mj_geomDistance(m, d, g, obj_g, 0.01, ft) > -1e-4, g
    # the coupled joints follow their drivers in the key
    np.testing.assert_allclose(h.coupled_qpos(m.key_qpos[0]), m.key_qpos[0], atol=1e-12)


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--object", "cone:0.03"], "--object: expected sphere:R"),
        (["--object", "sphere:-1"], "--object: sphere needs 1 positive size"),
        (["--object", "mesh:/no/such.stl"], "--object: mesh file not found"),
        (["--at", "0,0"], "--at: expected three finite numbers"),
        (["--name", 'a"b'], "--name: expected a MuJoCo name"),
        (["--at", "0,0,2"], "cannot reach the object at [0.0, 0.0, 2.0]"),
        (["--tips", "ff_tip,nope"], "no geom or body named 'nope'"),
    ],
)
def test_grasp_bad_input_is_one_line(tmp_path, capsys, extra, needle):
    out = tmp_path / "g.xml"
    args = ["grasp", HAND_FILE, "--tips", TIPS, "--out", str(out)]
    if "--tips" in extra:
        args = ["grasp", HAND_FILE, "--out", str(out)]
    rc = main(args + extra)
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists() and not list(tmp_path.iterdir())


@full_tier("CI writes and checks the grasp scene (test_grasp_writes_...); simulate's own tests cover its engine")
def test_simulate_runs_on_a_written_grasp_scene(tmp_path):
    out = tmp_path / "scene_grasp.xml"
    assert main(["grasp", HAND_FILE, "--tips", TIPS, "--out", str(out)]) == 0
    log = tmp_path / "log.npz"
    assert main(["simulate", "--scene", str(out), "--tips", TIPS, "--seconds", "1", "--out", str(log)]) == 0
    r = np.load(log)
    assert r["qpos"].shape[0] >= 40 and np.all(np.isfinite(r["true_point_local"]))


def test_mjx_simulate_without_a_collision_function_is_one_line(tmp_path, capsys):
    """MJX lacks some collision pairs (cylinder-mesh): simulate --engine mjx says so in one line
    (it raised a KeyError from MJX's driver)."""
    out = tmp_path / "scene.xml"
    assert main(["grasp", HAND_FILE, "--tips", TIPS, "--object", "cylinder:0.025,0.02", "--out", str(out)]) == 0
    capsys.readouterr()
    log = tmp_path / "log.npz"
    rc = main(["simulate", "--engine", "mjx", "--scene", str(out), "--tips", TIPS, "--seconds", "1", "--out", str(log)])
    err = capsys.readouterr().err
    assert rc == 2 and "MJX has no collision function for a cylinder and a mesh" in err, err
    assert len(err.strip().splitlines()) == 1 and not log.exists()
