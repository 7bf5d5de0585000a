"""Objects for the tabletop: procedural textured shapes and a loader for scanned meshes.

Every object is a ``TexturedMesh`` in its own frame: metres, z up, the origin at the
centre of the bottom of its bounding box, so that identity pose rests it on the table.
UVs follow the OBJ/glTF convention (v = 0 at the bottom row of the texture image).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class ObjectError(ValueError):
    """A mesh or texture that cannot be used, with the file and what to do."""


@dataclass
class TexturedMesh:
    """A UV-textured triangle mesh.

    vertices [V,3] float64 m (object frame); faces [F,3] int64 (counter-clockwise seen
    from outside); uv [V,2] float64 in [0,1]; texture [h,w,3] uint8 (row 0 = top);
    mass kg; source: file it came from, or "procedural:<name>".
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    mass: float = 0.15
    source: str = ""
    scale: float = 1.0
    meta: dict = field(default_factory=dict)

    @property
    def extents(self) -> np.ndarray:
        return self.vertices.max(0) - self.vertices.min(0)

    def trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def digest(self) -> str:
        h = hashlib.sha1()
        for a in (self.vertices, self.faces, self.uv, self.texture):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:12]


# ---------------------------------------------------------------------------------- textures
def _smooth_noise(h: int, w: int, rng: np.random.Generator, octaves: int = 5) -> np.ndarray:
    """[h,w,3] in [0,1]: a sum of random plane waves, so no two patches look alike."""
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    out = np.zeros((h, w, 3))
    for o in range(octaves):
        for c in range(3):
            for _ in range(3):
                f = (2 + 3 * o) * rng.uniform(0.6, 1.4)
                ang = rng.uniform(0, np.pi)
                ph = rng.uniform(0, 2 * np.pi)
                out[..., c] += np.sin(2 * np.pi * f * (np.cos(ang) * xx + np.sin(ang) * yy) + ph) / (1 + o)
    out -= out.min((0, 1))
    out /= out.max((0, 1)) + 1e-9
    return out


def procedural_texture(
    seed: int, size: int = 512, bottom_tile: int | None = 5, tiles: tuple[int, int] = (3, 2)
) -> np.ndarray:
    """A texture atlas of ``tiles`` (cols, rows) distinct non-repeating patterns.

    Each tile gets smooth colour noise, random discs and a fine grid; ``bottom_tile``
    (index row-major from the top-left) gets a bold checkerboard in other colours, so the
    bottom face is recognisably different. Returns [size,size,3] uint8.
    """
    rng = np.random.default_rng(seed)
    cols, rows = tiles
    th, tw = size // rows, size // cols
    img = np.zeros((size, size, 3))
    for t in range(cols * rows):
        r, c = divmod(t, cols)
        tile = 0.25 + 0.6 * _smooth_noise(th, tw, rng)
        yy, xx = np.mgrid[0:th, 0:tw]
        for _ in range(int(rng.integers(6, 12))):  # discs
            cy, cx, rad = rng.uniform(0, th), rng.uniform(0, tw), rng.uniform(0.04, 0.12) * tw
            m = (yy - cy) ** 2 + (xx - cx) ** 2 < rad**2
            tile[m] = rng.uniform(0, 1, 3)
        grid = ((yy % 32) < 2) | ((xx % 32) < 2)
        tile[grid] *= 0.3
        if bottom_tile is not None and t == bottom_tile:
            chk = ((yy // 24 + xx // 24) % 2).astype(bool)
            a, b = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
            tile = np.where(chk[..., None], a * 0.9 + 0.1, b * 0.3)
        img[r * th : (r + 1) * th, c * tw : (c + 1) * tw] = tile
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def atlas_uv(
    vertices: np.ndarray, faces: np.ndarray, tiles: tuple[int, int] = (3, 2)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Box-project each face into one of six atlas tiles by its dominant normal direction.

    Returns new (vertices, faces, uv) with vertices duplicated per face so seams are exact.
    Tile order (row-major from the top-left of the image): +x, -x, +y, -y, +z, -z (bottom).
    """
    tri = vertices[faces]  # [F,3,3]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ax = np.abs(n).argmax(1)
    sign = np.take_along_axis(n, ax[:, None], 1)[:, 0] >= 0
    tile = ax * 2 + (~sign)  # 0:+x 1:-x 2:+y 3:-y 4:+z 5:-z
    lo, hi = vertices.min(0), vertices.max(0)
    span = np.maximum(hi - lo, 1e-9)
    cols, rows = tiles
    V = tri.reshape(-1, 3)
    t = np.repeat(tile, 3)
    a = np.repeat(ax, 3)
    # in-plane coordinates (the two axes other than the dominant one), normalised to [0,1]
    u_ax = np.where(a == 0, 1, 0)
    v_ax = np.where(a == 2, 1, 2)
    u = (V[np.arange(len(V)), u_ax] - lo[u_ax]) / span[u_ax]
    v = (V[np.arange(len(V)), v_ax] - lo[v_ax]) / span[v_ax]
    r, c = np.divmod(t, cols)
    margin = 0.02
    uu = (c + margin + (1 - 2 * margin) * u) / cols
    vv = 1.0 - (r + margin + (1 - 2 * margin) * (1 - v)) / rows  # OBJ convention: v up
    return V, np.arange(len(V)).reshape(-1, 3), np.stack([uu, vv], 1)


def plain_texture(
    colours, seed: int, size: int = 512, tiles: tuple[int, int] = (3, 2), noise: float = 0.03
) -> np.ndarray:
    """An atlas (``atlas_uv``'s tile order: +x, -x, +y, -y, +z, -z) of flat colours, one
    per tile (RGB in [0,1]), with a faint smooth noise of amplitude ``noise``: the
    low-texture surfaces that registration by appearance finds hard. Returns
    [size,size,3] uint8."""
    rng = np.random.default_rng(seed)
    cols, rows = tiles
    th, tw = size // rows, size // cols
    img = np.zeros((size, size, 3))
    for t, c in enumerate(colours):
        r, k = divmod(t, cols)
        img[r * th : (r + 1) * th, k * tw : (k + 1) * tw] = np.asarray(c, float) + noise * (
            _smooth_noise(th, tw, rng, octaves=2) - 0.5
        )
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _finish(name: str, mesh, seed: int, mass: float, texture: np.ndarray | None = None) -> TexturedMesh:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    lo, hi = v.min(0), v.max(0)
    v = v - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    V, F, UV = atlas_uv(v, f)
    tex = procedural_texture(seed) if texture is None else texture
    return TexturedMesh(name=name, vertices=V, faces=F, uv=UV, texture=tex, mass=mass, source=f"procedural:{name}")


def _cup(radius: float, height: float, wall: float, sections: int = 48):
    import trimesh

    # closed profile (r, z) revolved about z: outer wall, rim, inner wall, inner floor
    prof = np.array(
        [[0.0, 0.0], [radius, 0.0], [radius, height], [radius - wall, height], [radius - wall, wall], [0.0, wall]]
    )
    return trimesh.creation.revolve(prof, sections=sections)


def procedural_object(name: str) -> TexturedMesh:
    """One of the built-in objects (see ``PROCEDURAL_OBJECTS``)."""
    import trimesh

    if name not in PROCEDURAL_OBJECTS:
        raise ObjectError(
            f"unknown object {name!r}; built-in objects: {', '.join(sorted(PROCEDURAL_OBJECTS))}, or give a path to a "
            "mesh file or folder"
        )
    kind, args, seed, mass = PROCEDURAL_OBJECTS[name]
    if kind == "box":
        mesh = trimesh.creation.box(extents=args)
        mesh = mesh.subdivide().subdivide()
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=args[0], height=args[1], sections=48)
        if len(args) > 2:  # flattened: an elliptic section, args[2] times as deep as wide
            mesh.apply_scale([1.0, args[2], 1.0])
    elif kind == "ellipsoid":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        mesh.apply_scale(args)
    elif kind == "cup":
        mesh = _cup(*args)
    elif kind == "capsule":
        mesh = trimesh.creation.capsule(height=args[1], radius=args[0], count=[24, 24])
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    else:  # pragma: no cover - table is static
        raise AssertionError(kind)
    tex = plain_texture(PLAIN_TEXTURES[name], seed) if name in PLAIN_TEXTURES else None
    return _finish(name, mesh, seed, mass, tex)


# name: (shape, parameters (m), texture seed, mass kg). The last four are hard cases for
# registration after a knock-over (docs/perception.md): near-symmetric shapes whose sides
# differ only in appearance, a thin tube that rolls when it falls, a surface with no texture.
PROCEDURAL_OBJECTS: dict[str, tuple[str, tuple, int, float]] = {
    "block": ("box", (0.09, 0.07, 0.05), 1, 0.20),  # squat: slides when pushed
    "tall_box": ("box", (0.05, 0.04, 0.16), 2, 0.15),  # tall: topples when knocked
    "can": ("cylinder", (0.033, 0.12), 3, 0.20),
    "ball": ("ellipsoid", (0.04, 0.035, 0.03), 4, 0.10),
    "cup": ("cup", (0.04, 0.09, 0.006), 5, 0.12),  # concave
    "bar": ("capsule", (0.02, 0.12), 6, 0.08),  # long, lying down
    "flat_bottle": (
        "cylinder",
        (0.035, 0.16, 0.45),
        7,
        0.15,
    ),  # flattened: front and back look alike in shape, not in texture
    "two_tone_box": ("box", (0.05, 0.035, 0.16), 8, 0.15),  # front and back differ only in colour (PLAIN_TEXTURES)
    "thin_tube": ("cylinder", (0.012, 0.16), 9, 0.05),  # rolls after it falls
    "plain_can": ("cylinder", (0.03, 0.13), 10, 0.18),  # one flat colour all over (PLAIN_TEXTURES)
}

_GREY = (0.55, 0.55, 0.52)
# flat colours per atlas tile (+x, -x, +y, -y, +z, -z) for the objects that have no pattern
PLAIN_TEXTURES: dict[str, tuple[tuple[float, float, float], ...]] = {
    "two_tone_box": (_GREY, _GREY, (0.75, 0.2, 0.15), (0.15, 0.3, 0.7), _GREY, _GREY),
    "plain_can": ((0.35, 0.6, 0.4),) * 6,
}


# ---------------------------------------------------------------------------------- loading
_LAYOUTS = (
    "Scan/Scan.obj",
    "meshes/model.obj",
    "google_16k/textured.obj",
    "textured.obj",
    "model.obj",
    "scene.gltf",
    "model.glb",
)


def resolve_mesh_path(path: str | Path) -> Path:
    """A mesh file, or the mesh inside a dataset folder (OmniObject3D, GSO, YCB, ours)."""
    p = Path(path).expanduser()
    if p.is_file():
        return p
    if p.is_dir():
        for rel in _LAYOUTS:
            if (p / rel).is_file():
                return p / rel
        found = sorted(list(p.glob("*.obj")) + list(p.glob("*.glb")) + list(p.glob("*.gltf")))
        if len(found) == 1:
            return found[0]
        raise ObjectError(
            f"{p}: no mesh found; expected one of {', '.join(_LAYOUTS)} or a single .obj/.glb/.gltf file in the folder"
        )
    raise ObjectError(f"{p}: no such file or folder")


def load_mesh(path: str | Path, scale: float = 1.0, mass: float = 0.15, max_faces: int = 60_000) -> TexturedMesh:
    """Load a textured OBJ (+MTL + image) or GLB/glTF and put it in the object frame.

    Args:
        path: a mesh file or a dataset folder (see ``resolve_mesh_path``).
        scale: multiply coordinates by this (e.g. 0.001 for millimetre files).
        mass: kg, for physics.
        max_faces: larger meshes are rejected with advice to decimate them.

    Raises ObjectError naming the file for: unreadable files, meshes without UVs or
    texture image, empty meshes, non-finite coordinates and sizes outside 1 cm - 1.5 m.
    """
    import trimesh

    f = resolve_mesh_path(path)
    try:
        loaded = trimesh.load(str(f), force="mesh", process=False, maintain_order=True)
    except Exception as e:
        raise ObjectError(f"{f}: cannot read mesh ({type(e).__name__}: {e})") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ObjectError(f"{f}: the file holds no triangles")
    if len(loaded.faces) > max_faces:
        raise ObjectError(
            f"{f}: {len(loaded.faces)} faces is more than {max_faces}; decimate it first (e.g. Blender's Decimate "
            "modifier)"
        )
    v = np.asarray(loaded.vertices, dtype=np.float64) * scale
    if not np.isfinite(v).all():
        raise ObjectError(f"{f}: vertex coordinates contain NaN or inf")
    visual = loaded.visual
    uv = getattr(visual, "uv", None)
    image = None
    mat = getattr(visual, "material", None)
    if mat is not None:
        image = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
    if uv is None or len(uv) != len(v):
        raise ObjectError(f"{f}: the mesh has no texture coordinates (UVs); a textured mesh is needed")
    if image is None:
        raise ObjectError(
            f"{f}: no texture image found (check the .mtl file's map_Kd line and that the image file exists next to it)"
        )
    tex = np.asarray(image.convert("RGB"), dtype=np.uint8)
    ext = v.max(0) - v.min(0)
    size = float(np.linalg.norm(ext))
    if not 0.01 <= size <= 1.5:
        raise ObjectError(
            f"{f}: bounding-box diagonal is {size:.4g} m after scale {scale}; objects must be 1 cm to 1.5 m (is the "
            "file in millimetres? try scale=0.001)"
        )
    lo, hi = v.min(0), v.max(0)
    shift = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    v = v - shift
    uvs = (
        np.asarray(uv, dtype=np.float64) % 1.0
        if (np.asarray(uv) > 1).any() or (np.asarray(uv) < 0).any()
        else np.asarray(uv, dtype=np.float64)
    )
    return TexturedMesh(
        name=f.parent.name if f.stem in ("textured", "model", "Scan") else f.stem,
        vertices=v,
        faces=np.asarray(loaded.faces, dtype=np.int64),
        uv=uvs,
        texture=tex,
        mass=mass,
        source=str(f.resolve()),
        scale=scale,
        meta={"offset": (-shift).tolist()},
    )


def get_object(name_or_path: str, scale: float = 1.0) -> TexturedMesh:
    """A built-in object by name, or a mesh loaded from a path."""
    if name_or_path in PROCEDURAL_OBJECTS:
        return procedural_object(name_or_path)
    p = Path(name_or_path).expanduser()
    if not p.exists():
        raise ObjectError(
            f"{name_or_path!r} is neither a built-in object ({', '.join(sorted(PROCEDURAL_OBJECTS))}) nor an existing "
            "path"
        )
    return load_mesh(p, scale=scale)


def save_obj(mesh: TexturedMesh, folder: str | Path, stem: str = "mesh") -> Path:
    """Write ``mesh`` as OBJ + MTL + PNG texture into ``folder``; returns the OBJ path."""
    from PIL import Image

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(mesh.texture).save(folder / f"{stem}.png")
    (folder / f"{stem}.mtl").write_text(f"newmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {stem}.png\n")
    lines = [f"mtllib {stem}.mtl", "usemtl material0"]
    lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.7f} {v:.7f}" for u, v in mesh.uv]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in mesh.faces + 1]
    path = folder / f"{stem}.obj"
    path.write_text("\n".join(lines) + "\n")
    return path
