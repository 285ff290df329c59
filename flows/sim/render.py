"""Rendering of a simulated room as a D435 sees it: colour, aligned depth and instance ids.

Rays are cast with open3d's RaycastingScene (one geometry per object part, so the hit tells
the object), and shading is vectorised numpy: procedural appearance per material from a
periodic noise tile sampled in each object's own frame (textures stay on the object), Lambert
plus Blinn-Phong lighting, a soft reflection of the lit ceiling in moulded plastic (which
otherwise would look like a poster: one flat colour), glass that shows what is behind it, auto-exposure drift,
vignetting and sensor noise. Depth follows the D435's stereo model: Gaussian noise in
disparity (so the error grows with distance squared), sub-pixel quantisation, 1 mm units,
no data below 0.28 m or beyond range, at depth edges, from glass and from dark shiny surfaces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from matlens.flows.sim.room import Room, SimObject

# Written into each session's metadata; a change to what the same seed renders bumps it.
# 2: every frame draws its own camera and depth noise (1: a bank of two fields at shifted offsets).
RENDERER_VERSION = "2"

# D435 stereo model: depth imager focal length (px at 640 wide), baseline, disparity noise.
STEREO_F, BASELINE, DISPARITY_SIGMA, SUBPIXEL = 383.0, 0.050, 0.08, 1 / 32
MIN_Z, MAX_Z = 0.28, 6.0
TILE = 512

# Appearance parameters: specular strength, shininess, chance of no depth return.
SHINE = {"wood": (0.15, 20), "metal": (0.7, 40), "cardboard": (0.03, 8), "cloth": (0.02, 5),
         "plastic": (0.45, 60), "paper": (0.05, 10), "rubber": (0.08, 12), "sponge": (0.01, 4),
         "ceramic": (0.8, 90), "glass": (0.9, 120), "melamine": (0.5, 70), "fiber": (0.03, 6), "polyester": (0.08, 15),
         "wall": (0.03, 8), "floor": (0.08, 25), "ceiling": (0.0, 1)}
SHEEN = {"plastic": 0.45}  # strength of the reflection of the ceiling in glossy plastic
LIGHT = np.array([0.35, 0.25, 0.9], np.float32) / np.float32(np.linalg.norm([0.35, 0.25, 0.9]))
PALETTE = np.array([[0.85, 0.15, 0.12], [0.12, 0.35, 0.8], [0.15, 0.6, 0.25], [0.95, 0.75, 0.1],
                    [0.92, 0.92, 0.9], [0.1, 0.1, 0.12], [0.55, 0.2, 0.6], [0.95, 0.45, 0.1]])


@dataclass
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def d435(cls, width: int = 640, height: int = 480) -> "Camera":
        """The D435 colour intrinsics of DESIGN.md (thesis table 4.1), scaled to the resolution."""
        sx, sy = width / 640, height / 480
        return cls(width, height, 614.84313 * sx, 615.08581 * sy, 318.10321 * sx, 246.00543 * sy)

    def rays_optical(self) -> np.ndarray:
        """Unit ray directions in the optical frame (x right, y down, z forward), H x W x 3."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1)
        return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


@dataclass
class Frame:
    rgb: np.ndarray        # H x W x 3 uint8
    depth_mm: np.ndarray   # H x W uint16, 0 = no return
    instances: np.ndarray  # H x W uint16, object id (0 = walls, floor, ceiling)
    depth_true: np.ndarray  # H x W float32 metres (exact z of the first surface)


def _periodic_noise(rng: np.random.Generator, size: int, falloff: float) -> np.ndarray:
    """Tileable fractal noise in [0, 1]: white noise shaped by 1/f^falloff in the Fourier domain."""
    f = np.fft.fftfreq(size)
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    fr[0, 0] = 1.0
    spectrum = np.fft.fft2(rng.normal(size=(size, size))) / fr ** falloff
    spectrum[0, 0] = 0
    n = np.real(np.fft.ifft2(spectrum))
    return ((n - n.min()) / (n.max() - n.min())).astype(np.float32)


class Renderer:
    def __init__(self, room: Room, camera: Camera, seed: int):
        self.room, self.camera = room, camera
        rng = np.random.default_rng([seed, 99])
        self.noise = _periodic_noise(rng, TILE, 1.0)          # smooth, for blotches and grain warp
        self.fine = _periodic_noise(rng, TILE, 0.35)          # rough, for speckle and pores
        self.scene = o3d.t.geometry.RaycastingScene()
        self.geom_object: list[int] = []   # geometry id -> object id (0 = structure)
        self.geom_look: list[str] = []
        self._objects = {o.id: o for o in room.objects}
        self._frames = {o.id: (o.position.astype(np.float32), o.rotation.astype(np.float32)) for o in room.objects}
        for look, mesh in structure_meshes(room):
            self._add(self.scene, mesh, 0, look)
        self.object_scenes: dict[int, o3d.t.geometry.RaycastingScene] = {}
        for obj in room.objects:
            own = o3d.t.geometry.RaycastingScene()
            for part in obj.parts:
                mesh = part_mesh(obj, part)
                self._add(self.scene, mesh, obj.id, part.look or obj.look)
                own.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
            self.object_scenes[obj.id] = own
        self.object_of = np.array(self.geom_object + [0], dtype=np.uint16)  # index len = no hit
        self.look_of = np.array(self.geom_look + ["none"])
        self.glass_of = self.look_of == "glass"
        self.rays_opt = camera.rays_optical()
        self.z_of_t = self.rays_opt[..., 2]  # depth z = t * (ray . optical axis)
        self.seed = seed
        h, w = camera.height, camera.width
        yy, xx = np.mgrid[0:h, 0:w]
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        self.vignette = (1.0 - 0.28 * r2).astype(np.float32)[..., None]

    def _add(self, scene, mesh, object_id: int, look: str) -> None:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        self.geom_object.append(object_id)
        self.geom_look.append(look)

    # ---- one frame ------------------------------------------------------------------
    def render(self, T_world_cam: np.ndarray, frame_index: int, exposure: float) -> Frame:
        h, w = self.camera.height, self.camera.width
        R, t = T_world_cam[:3, :3].astype(np.float32), T_world_cam[:3, 3].astype(np.float32)
        dirs = self.rays_opt.reshape(-1, 3) @ R.T
        origins = np.broadcast_to(t, dirs.shape)
        hit = self.scene.cast_rays(o3d.core.Tensor(np.concatenate([origins, dirs], 1)))
        t_hit = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy()
        normals = hit["primitive_normals"].numpy()
        missing = ~np.isfinite(t_hit)
        gid = np.where(missing, len(self.geom_object), gid).astype(np.int64)
        t_hit = np.where(missing, 0.0, t_hit)
        points = origins + dirs * t_hit[:, None]
        colour, dark_shiny = self._shade(points, normals, dirs, gid)

        glass = self.glass_of[gid]
        if glass.any():  # see through: shade what the ray meets behind the glass
            gi = np.nonzero(glass)[0]
            behind = self.scene.cast_rays(o3d.core.Tensor(np.concatenate([points[gi] + dirs[gi] * 0.01, dirs[gi]], 1)))
            bt = behind["t_hit"].numpy()
            bt = np.where(np.isfinite(bt), bt, 0.0)
            bgid = behind["geometry_ids"].numpy().astype(np.int64)
            bgid = np.where(np.isfinite(behind["t_hit"].numpy()), bgid, len(self.geom_object))
            bpoints = points[gi] + dirs[gi] * (0.01 + bt[:, None])
            bcol, _ = self._shade(bpoints, behind["primitive_normals"].numpy(), dirs[gi], bgid)
            colour[gi] = 0.5 * bcol * np.array([0.85, 0.95, 0.95]) + 0.5 * colour[gi]
            behind_t = t_hit[gi] + 0.01 + bt
        z = (t_hit * self.z_of_t.reshape(-1)).astype(np.float32)

        # camera: exposure, vignetting, noise, 8 bits. Each frame draws its own noise (seeded by the
        # frame): a bank of fields reused at shifted offsets gave odometry a pattern that moves
        # between frames, and point-to-plane followed it 0.57 cm along the motion (session 19).
        rng = np.random.default_rng([self.seed, 7, frame_index])
        noise = rng.standard_normal((h, w, 3), dtype=np.float32)
        img = colour.reshape(h, w, 3) * exposure * self.vignette
        img = img + noise * (0.008 + 0.018 * np.sqrt(np.clip(img, 0, 1)))
        rgb = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)

        # depth: stereo noise in disparity, quantisation, dropouts
        uni = rng.random(h * w, dtype=np.float32)
        zq = z.copy()
        if glass.any():
            wrong = uni[gi] < 0.3  # a few glass pixels return the surface behind, the rest nothing
            zq[gi] = np.where(wrong, behind_t * self.z_of_t.reshape(-1)[gi], 0.0)
        scale = self.camera.width / 640
        fb = STEREO_F * scale * BASELINE
        with np.errstate(divide="ignore"):
            disparity = fb / np.where(zq > 0, zq, np.inf)
        disparity = disparity + rng.standard_normal(h * w, dtype=np.float32) * DISPARITY_SIGMA
        disparity = np.round(disparity / SUBPIXEL) * SUBPIXEL
        with np.errstate(divide="ignore"):
            zn = np.where(disparity > 0, fb / disparity, 0.0)
        invalid = (zq <= MIN_Z) | (zq > MAX_Z) | missing
        invalid |= dark_shiny & (uni < 0.6)
        invalid |= uni > 0.997  # speckle dropouts
        zimg = z.reshape(h, w)
        edge = np.zeros((h, w), bool)
        dzx = np.abs(np.diff(zimg, axis=1)) > 0.04 * zimg[:, 1:]
        dzy = np.abs(np.diff(zimg, axis=0)) > 0.04 * zimg[1:, :]
        edge[:, 1:] |= dzx
        edge[:, :-1] |= dzx
        edge[1:, :] |= dzy
        edge[:-1, :] |= dzy
        invalid |= edge.reshape(-1) & (uni < 0.7)
        depth_mm = np.where(invalid, 0, np.clip(np.round(zn * 1000), 0, 65535)).astype(np.uint16)
        instances = self.object_of[gid].reshape(h, w)
        return Frame(rgb.reshape(h, w, 3), depth_mm.reshape(h, w), instances, zimg)

    def unoccluded_pixels(self, obj: SimObject, T_world_cam: np.ndarray, stride: int = 2) -> int:
        """Pixels the object would cover with nothing in front of it (estimated on a grid)."""
        cam = self.camera
        T_cam_world = np.linalg.inv(T_world_cam)
        pc = obj.corners() @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        if (pc[:, 2] <= 0.01).all():
            return 0
        front = pc[pc[:, 2] > 0.01]
        if len(front) < 8:  # partly behind the camera: bound by the whole image
            x0, y0, x1, y1 = 0, 0, cam.width, cam.height
        else:
            u = front[:, 0] / front[:, 2] * cam.fx + cam.cx
            v = front[:, 1] / front[:, 2] * cam.fy + cam.cy
            x0, x1 = int(max(0, np.floor(u.min()))), int(min(cam.width, np.ceil(u.max()) + 1))
            y0, y1 = int(max(0, np.floor(v.min()))), int(min(cam.height, np.ceil(v.max()) + 1))
        if x1 <= x0 or y1 <= y0:
            return 0
        sub = self.rays_opt[y0:y1:stride, x0:x1:stride].reshape(-1, 3) @ T_world_cam[:3, :3].T.astype(np.float32)
        origins = np.broadcast_to(T_world_cam[:3, 3].astype(np.float32), sub.shape)
        hits = self.object_scenes[obj.id].test_occlusions(o3d.core.Tensor(np.concatenate([origins, sub], 1))).numpy()
        return int(hits.sum()) * stride * stride

    # ---- appearance -----------------------------------------------------------------
    def _shade(self, points, normals, dirs, gid):
        """Lit colour per ray and a mask of dark shiny surfaces (which the D435 often misses).

        Rays are sorted by geometry once so each part's pixels are one contiguous slice.
        """
        n = len(points)
        order = np.argsort(gid.astype(np.uint16), kind="stable")  # radix sort: ids are small
        sorted_gid = gid[order]
        P, N, D = (np.take(a, order, axis=0) for a in (points, normals, dirs))  # take: 3x faster than a[order]
        nd = np.einsum("ij,ij->i", N, D)
        N[nd > 0] *= -1  # normals towards the camera
        colour = np.zeros((n, 3), np.float32)
        spec_k = np.zeros(n, np.float32)
        shininess = np.ones(n, np.float32)
        dark_shiny = np.zeros(n, bool)
        sheen = np.zeros(n, np.float32)
        starts = np.concatenate([[0], np.flatnonzero(np.diff(sorted_gid)) + 1, [n]])
        for lo, hi in zip(starts[:-1], starts[1:]):
            g = sorted_gid[lo]
            look = self.look_of[g]
            if look == "none":
                continue
            obj = self._objects.get(int(self.object_of[g]))
            if obj is None:
                local, nloc, seed, tint = P[lo:hi], N[lo:hi], 12345, np.ones(3, np.float32)
            else:
                pos, rot = self._frames[obj.id]
                local, nloc, seed, tint = (P[lo:hi] - pos) @ rot, N[lo:hi] @ rot, obj.seed, obj.tint
            u, v = _planar_uv(local, nloc)
            albedo = self._albedo(look, u, v, local, seed, tint)
            colour[lo:hi] = albedo
            ks, sh = SHINE.get(look, (0.1, 10))
            spec_k[lo:hi], shininess[lo:hi] = ks, sh
            sheen[lo:hi] = SHEEN.get(look, 0.0)
            if ks >= 0.4:
                dark_shiny[lo:hi] = albedo.mean(1) < 0.25
        light = LIGHT
        ndl = np.clip(N @ light, 0, 1)
        lit = colour * (0.38 + 0.5 * ndl + 0.22 * np.abs(nd))[:, None]
        shiny = np.nonzero(spec_k >= 0.1)[0]  # Blinn-Phong highlight where the surface is glossy
        half = light - D[shiny]
        half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
        ndh = np.clip(np.einsum("ij,ij->i", N[shiny], half), 1e-6, 1)
        lit[shiny] += (0.7 * spec_k[shiny] * np.exp(shininess[shiny] * np.log(ndh)))[:, None]
        glossy = np.nonzero(sheen)[0]  # moulded plastic: a soft mirror image of the lit ceiling
        up = D[glossy, 2] - 2 * (D[glossy] * N[glossy]).sum(1) * N[glossy, 2]  # reflected ray, z
        lit[glossy] += (sheen[glossy] * np.clip(up, 0, 1) ** 1.5)[:, None]
        back = np.empty_like(order)
        back[order] = np.arange(n)
        return np.take(lit, back, axis=0), np.take(dark_shiny, back)

    def _tile(self, tile, u, v, scale, seed):
        off = (seed * 2654435761) & 0xFFFFFF
        iu = (u * scale + (off & 511)).astype(np.int64) & (TILE - 1)
        iv = (v * scale + ((off >> 9) & 511)).astype(np.int64) & (TILE - 1)
        return tile[iv, iu]

    def _albedo(self, look, u, v, local, seed, tint):
        """Procedural colour of a surface point (u, v metres in the object's frame)."""
        T, N, F = self._tile, self.noise, self.fine
        rng = np.random.default_rng(seed)
        n = len(u)
        if look == "wood":
            base = np.array([0.58, 0.38, 0.2]) * tint * rng.uniform(0.7, 1.1)
            warp = T(N, u, v, 60, seed) * 6
            rings = 0.5 + 0.5 * np.sin(2 * math.pi * (v * rng.uniform(25, 45) + warp))
            shade = 0.72 + 0.2 * rings + 0.12 * T(F, u, v * 0.2, 900, seed + 1)
            return base * shade[:, None]
        if look == "metal":
            if seed % 3 == 0:  # painted metal
                base = PALETTE[seed % len(PALETTE)] * 0.7 + 0.15
                return base * (0.9 + 0.1 * T(N, u, v, 300, seed))[:, None]
            streak = T(F, u * 0.02, v, 1400, seed)  # brushed: stretched along u
            grey = 0.5 + 0.18 * streak + 0.08 * T(N, u, v, 80, seed + 3)
            return grey[:, None] * np.array([0.95, 0.97, 1.02]) * tint ** 0.3
        if look == "cardboard":
            base = np.array([0.64, 0.47, 0.29]) * tint ** 0.5
            corr = 0.05 * np.sin(2 * math.pi * local[:, 2] / 0.008)
            blotch = 0.12 * (T(N, u, v, 40, seed) - 0.5)
            tape = (np.abs(u - rng.uniform(-0.05, 0.05)) < 0.024) * 0.15
            return base * (0.92 + corr + blotch + tape)[:, None]
        if look in ("cloth", "fiber", "polyester"):
            period = {"cloth": 0.004, "fiber": 0.0025, "polyester": 0.0012}[look]
            weave = ((np.floor(u / period) + np.floor(v / period)) % 2) * 2 - 1
            base = {"cloth": PALETTE[seed % len(PALETTE)] * 0.75 + 0.1,
                    "fiber": np.array([0.22, 0.25, 0.33]) * tint,
                    "polyester": np.array([0.88, 0.88, 0.86])}[look]
            wrinkle = 0.15 * (T(N, u, v, 25, seed) - 0.5)
            return base * (0.9 + 0.07 * weave + wrinkle + 0.05 * T(F, u, v, 700, seed))[:, None]
        if look == "plastic":
            base = PALETTE[seed % len(PALETTE)]  # moulded in one colour, a fine stipple grain
            return base * (0.96 + 0.03 * T(N, u, v, 100, seed) + 0.05 * T(F, u, v, 1800, seed))[:, None]
        if look == "paper":
            colours = PALETTE[rng.integers(len(PALETTE), size=4)]
            blocks = np.floor(T(N, u, v, 8, seed) * 4).astype(int).clip(0, 3)
            printed = np.where((T(N, u, v, 3, seed + 5) > 0.45)[:, None], colours[blocks], 0.93)
            text = ((local[:, 2] * 45) % 1 < 0.4) & (T(F, u, v, 400, seed) > 0.45) & (local[:, 2] < 0.35)
            return np.where(text[:, None], 0.15, printed) * (0.97 + 0.03 * T(F, u, v, 900, seed))[:, None]
        if look == "rubber":
            ribs = 0.04 * np.sin(2 * math.pi * u / 0.02)
            return np.array([0.12, 0.12, 0.13]) * (1 + ribs + 0.3 * (T(F, u, v, 1500, seed) - 0.5))[:, None]
        if look == "sponge":
            pores = T(F, u, v, 2500, seed) < 0.35
            return np.array([0.88, 0.78, 0.25]) * np.where(pores, 0.55, 1.0)[:, None]
        if look == "ceramic":
            band = (np.abs(local[:, 2] - rng.uniform(0.05, 0.2)) < 0.01)[:, None]
            return np.where(band, PALETTE[seed % len(PALETTE)], np.array([0.92, 0.92, 0.9]))
        if look == "melamine":  # whiteboard face: white, faint smudges of old marker
            smudge = 0.06 * np.clip(T(N, u, v, 12, seed) - 0.55, 0, 1)
            return np.array([0.93, 0.94, 0.95]) * (1 - smudge)[:, None]
        if look == "glass":
            return np.broadcast_to(np.array([0.08, 0.1, 0.12]), (n, 3)) + 0.05 * T(N, u, v, 20, seed)[:, None]
        if look == "wall":
            return np.array([0.82, 0.81, 0.77]) * (0.97 + 0.05 * T(N, u, v, 30, 1))[:, None]
        if look == "floor":
            return np.array([0.42, 0.42, 0.45]) * (0.85 + 0.3 * T(F, u, v, 600, 2))[:, None]
        return np.full((n, 3), 0.9) * (0.98 + 0.02 * T(N, u, v, 30, 3))[:, None]


def _planar_uv(local: np.ndarray, normal: np.ndarray):
    """Texture coordinates from the two axes across the dominant normal axis (triplanar)."""
    axis = np.argmax(np.abs(normal), axis=1)
    u = np.where(axis == 0, local[:, 1], local[:, 0])
    v = np.where(axis == 2, local[:, 1], local[:, 2])
    return u, v


def part_mesh(obj: SimObject, part) -> o3d.geometry.TriangleMesh:
    sx, sy, sz = part.size
    if part.kind == "cyl":
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=sx / 2, height=sz, resolution=24)
    else:
        mesh = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
        mesh.translate((-sx / 2, -sy / 2, -sz / 2))
    mesh.translate(part.centre)
    mesh.rotate(obj.rotation, center=(0, 0, 0))
    mesh.translate(obj.position)
    return mesh


def structure_meshes(room: Room):
    """Floor, ceiling and the four walls as thin boxes around the room."""
    w, d, h, th = room.width, room.depth, room.height, 0.1
    boxes = [("floor", (w + 2 * th, d + 2 * th, th), (0, 0, -th / 2)),
             ("ceiling", (w + 2 * th, d + 2 * th, th), (0, 0, h + th / 2)),
             ("wall", (w + 2 * th, th, h), (0, -d / 2 - th / 2, h / 2)),
             ("wall", (w + 2 * th, th, h), (0, d / 2 + th / 2, h / 2)),
             ("wall", (th, d, h), (-w / 2 - th / 2, 0, h / 2)),
             ("wall", (th, d, h), (w / 2 + th / 2, 0, h / 2))]
    for look, size, centre in boxes:
        mesh = o3d.geometry.TriangleMesh.create_box(*size)
        mesh.translate(np.array(centre) - np.array(size) / 2)
        yield look, mesh
