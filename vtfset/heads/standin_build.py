"""The stand-in head's generator: the arrays of vtfset/assets/standin_head_v2.npz, deterministically
from a seed (what the head is: vtfset/heads/standin.py and docs/models.md)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtfset.heads.layout import FLAME_PARENTS, N_EXPRESSION, N_JOINTS, N_SHAPE, Joint
from vtfset.heads.standin import EXPRESSION_NAMES, N_ALBEDO, STANDIN_ASSET, Part

SHAPE_ASYMMETRIC_EVERY = 5  # one identity component in five is left asymmetric
# The v1 head's expression ranges, before issue 17 raised them towards FLAME's (docs/models.md):
# StandinConfig(**V1_EXPRESSION) regenerates the v1 head; the defaults are the shipped v2.
V1_EXPRESSION = {"expression_gains": (), "expression_tail_peak_mm": None}


@dataclass(frozen=True)
class StandinConfig:
    """Everything the generator reads. Lengths in metres, angles in degrees.

    The model's axes are FLAME's: x to the subject's left, y up, z out of the face. On the shell,
    longitude 0 faces +z and negative longitudes are on the subject's right (the image's left).
    """

    seed: int = 20240601
    n_longitude: int = 64  # even, so that the grid is mirror-symmetric with a column at longitude 0
    n_latitude: int = 36
    longitude_crowding: float = 0.55  # grid columns crowd towards the face (0 = uniform)
    latitude_crowding: float = 1.6  # extra row density around the face's centre ...
    crowded_latitude: float = -12.0  # ... centred here
    crowded_width: float = 28.0
    skull_radii: tuple[float, float, float] = (0.074, 0.104, 0.094)
    skull_centre: tuple[float, float, float] = (0.0, 0.0, -0.02)
    neck_radius: float = 0.052
    neck_centre_z: float = -0.035
    neck_bottom_y: float = -0.17
    neck_from_latitude: float = -38.0  # below this the shell bends into the neck
    mouth_latitude: float = -29.0
    mouth_half_width: float = 19.0  # longitude of the mouth corners
    eye_longitude: float = 24.0
    eye_latitude: float = 9.0
    eye_radius: float = 0.0115
    eye_protrusion: float = 0.006  # how far the eyeball's front stands out of the socket
    eye_grid: tuple[int, int] = (12, 10)  # longitudes, latitudes of each eyeball
    mouth_cavity_radii: tuple[float, float, float] = (0.024, 0.016, 0.018)
    mouth_cavity_grid: tuple[int, int] = (12, 8)
    jaw_hinge: tuple[float, float] = (-0.012, -0.012)  # (y, z) of the jaw joint, in front of the ears
    shape_sigma_mm: float = 3.0  # RMS displacement of identity component 1 at coefficient 1
    shape_decay: float = 0.6  # component k has sigma * k ** -decay
    # Issue 17's rescale towards FLAME's ranges (docs/models.md): the named movements scaled by these
    # gains, and the 30 random components normalised so that component 21 + j moves its furthest
    # vertex by tail_peak_mm * (1 + j) ** -tail_decay at coefficient 1. No gains and tail_peak_mm
    # None (V1_EXPRESSION) leave the random sizes to chance, as the v1 head did.
    expression_gains: tuple[tuple[str, float], ...] = (
        ("lips_press", 1.5), ("brows_raise", 1.25), ("inner_brows_raise", 1.33), ("nose_wrinkle", 1.6),
        ("chin_raise", 1.25))
    expression_tail_peak_mm: float | None = 4.0
    expression_tail_decay: float = 0.3
    n_shape_centres: int = 96
    albedo_sigma: float = 0.06
    position_step: float = 2.0**-20  # about 1 micrometre
    colour_step: float = 2.0**-12
    weight_step: float = 2.0**-12
    uv_step: float = 2.0**-16


def write_standin_asset(path: str | os.PathLike[str] = STANDIN_ASSET, config: StandinConfig = StandinConfig()) -> Path:
    """Generate the stand-in from config and save it as a compressed npz."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **generate_standin(config))
    return path


# --------------------------------------------------------------------------------------------
# Generation. Every float array is rounded to a power-of-two grid at the end (config.*_step):
# the transcendental functions and BLAS products used here may differ in their last bits from
# one CPU to another, and the rounding makes the result identical everywhere (and compressible).
# --------------------------------------------------------------------------------------------


def generate_standin(config: StandinConfig = StandinConfig()) -> dict[str, np.ndarray]:
    """All arrays of the stand-in asset, deterministically from config."""
    rng = np.random.default_rng(config.seed)
    shell = Shell(config)
    mesh = _assemble(config, shell)
    shape_basis = _identity_basis(config, mesh, rng)
    expression_basis = _expression_basis(config, mesh, rng)
    albedo_mean, albedo_basis = _albedo(config, mesh, rng)
    landmark_index, landmark_weights = _landmarks68(config, shell, mesh)
    q = _quantise
    return {
        "template": q(mesh.vertices, config.position_step),
        "shape_basis": q(shape_basis, config.position_step),
        "expression_basis": q(expression_basis, config.position_step),
        "joint_regressor": mesh.joint_regressor.astype(np.float32),
        "skinning_weights": q(mesh.skinning_weights, config.weight_step),
        "parents": np.array(FLAME_PARENTS, dtype=np.int32),
        "faces": mesh.faces.astype(np.int32),
        "uv_coords": q(mesh.uv_coords, config.uv_step),
        "uv_faces": mesh.uv_faces.astype(np.int32),
        "landmarks68_vertex_index": landmark_index.astype(np.int32),
        "landmarks68_weights": q(landmark_weights, config.weight_step),
        "albedo_mean": q(albedo_mean, config.colour_step),
        "albedo_basis": q(albedo_basis, config.colour_step),
        "vertex_part": mesh.part.astype(np.int8),
    }


def _quantise(array: np.ndarray, step: float) -> np.ndarray:
    return (np.round(np.asarray(array, dtype=np.float64) / step) * step).astype(np.float32)


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    """0 at edge0, 1 at edge1, smooth in between (edge0 > edge1 allowed)."""
    t = np.clip((np.asarray(x, dtype=np.float64) - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _bump(lon: np.ndarray, lat: np.ndarray, centre: tuple[float, float], radii: tuple[float, float]) -> np.ndarray:
    """A compact smooth bump on the shell's (longitude, latitude) grid: 1 at centre, 0 beyond radii."""
    d2 = ((lon - centre[0]) / radii[0]) ** 2 + ((lat - centre[1]) / radii[1]) ** 2
    return np.clip(1 - d2, 0.0, None) ** 2


def _gauss(lon: np.ndarray, lat: np.ndarray, centre: tuple[float, float], sigma: tuple[float, float]) -> np.ndarray:
    return np.exp(-0.5 * (((lon - centre[0]) / sigma[0]) ** 2 + ((lat - centre[1]) / sigma[1]) ** 2))


class Shell:
    """The skin surface as a function of (longitude, latitude) in degrees.

    Built in three steps: an ellipsoid skull bending into a neck; facial features as bumps along
    the skull's normal; the lips meet on the mouth latitude, where the mesh is cut open.
    """

    def __init__(self, config: StandinConfig) -> None:
        self.config = config
        u = -1 + 2 * np.arange(config.n_longitude) / config.n_longitude
        # Symmetric in u, so column n/2 sits at longitude 0 and the grid mirrors across it.
        self.longitudes = np.degrees(np.pi * u - config.longitude_crowding * np.sin(np.pi * u))
        self.latitudes = self._crowded_latitudes()

    def _crowded_latitudes(self) -> np.ndarray:
        c = self.config
        fine = np.linspace(-90.0, 90.0, 3601)
        density = 1 + c.latitude_crowding * np.exp(-0.5 * ((fine - c.crowded_latitude) / c.crowded_width) ** 2)
        cdf = np.concatenate([[0.0], np.cumsum((density[1:] + density[:-1]) / 2)])
        targets = cdf[-1] * np.arange(1, c.n_latitude + 1) / (c.n_latitude + 1)
        latitudes = np.interp(targets, cdf, fine)
        # One row lies exactly on the mouth line, where the lips are cut apart.
        latitudes[np.argmin(np.abs(latitudes - c.mouth_latitude))] = c.mouth_latitude
        return latitudes

    def uv(self, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
        """Texture coordinates (... x 2) of skin points given by longitude and latitude in degrees."""
        c = self.config
        u = np.linspace(-1.0, 1.0, 4001)
        lon_of_u = np.degrees(np.pi * u - c.longitude_crowding * np.sin(np.pi * u))
        column = (np.interp(lon, lon_of_u, u) + 1) / 2
        row = np.interp(lat, self.latitudes, np.arange(len(self.latitudes), dtype=np.float64))
        v = _SHELL_UV_BOTTOM + (1 - _SHELL_UV_BOTTOM) * (row + 1) / (len(self.latitudes) + 1)
        return np.stack(np.broadcast_arrays(column, v), -1)

    def points(self, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
        """Skin points (... x 3) at longitudes and latitudes in degrees."""
        c = self.config
        lon, lat = np.broadcast_arrays(np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64))
        t, p = np.radians(lon), np.radians(lat)
        ax, ay, az = c.skull_radii
        skull = np.stack([ax * np.cos(p) * np.sin(t), ay * np.sin(p), az * np.cos(p) * np.cos(t)], -1)
        skull = skull + np.array(c.skull_centre)
        normal = skull - np.array(c.skull_centre)
        normal = normal / np.array(c.skull_radii) ** 2
        normal = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
        surface = skull + self._relief(lon, lat)[..., None] * normal
        return self._into_neck(surface, lon, lat)

    def _relief(self, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
        """Height of the facial features above the skull, metres."""
        c = self.config
        front = _smoothstep(95.0, 40.0, np.abs(lon))
        ex, ey = c.eye_longitude, c.eye_latitude
        m = c.mouth_latitude
        h = np.zeros_like(lon)
        # Flatten the face a little: a skull is rounder than a face.
        h -= 0.006 * _gauss(lon, lat, (0.0, -5.0), (28.0, 30.0))
        # Lower face and chin stand forward of the ellipsoid (jaw, teeth, chin).
        h += 0.020 * _gauss(lon, lat, (0.0, m - 8.0), (22.0, 14.0))
        h += 0.008 * _gauss(lon, lat, (0.0, m - 20.0), (10.0, 6.0))
        # Nose: bridge, tip, wings.
        h += 0.010 * _gauss(lon, lat, (0.0, 2.0), (4.5, 10.0))
        h += 0.028 * _gauss(lon, lat, (0.0, -10.0), (5.5, 6.0))
        for side in (-1, 1):
            h += 0.010 * _gauss(lon, lat, (side * 6.5, -14.0), (3.5, 3.0))
            # Eye socket, brow ridge above it, cheekbone below-outside it.
            h -= 0.016 * _gauss(lon, lat, (side * ex, ey), (10.0, 5.0))
            h += 0.007 * _gauss(lon, lat, (side * (ex - 1.0), ey + 9.0), (12.0, 3.5))
            h += 0.008 * _gauss(lon, lat, (side * (ex + 14.0), ey - 16.0), (10.0, 7.0))
        # Lips: upper and lower, meeting in a shallow crease on the mouth line.
        h += 0.007 * _gauss(lon, lat, (0.0, m + 2.6), (c.mouth_half_width * 0.85, 2.2))
        h += 0.007 * _gauss(lon, lat, (0.0, m - 2.8), (c.mouth_half_width * 0.75, 2.6))
        h -= 0.003 * _gauss(lon, lat, (0.0, m), (c.mouth_half_width, 0.9))
        return h * front

    def _into_neck(self, surface: np.ndarray, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
        """Below neck_from_latitude, bend the skull into a vertical cylinder ending at the neck bottom."""
        c = self.config
        # The neck starts lower under the chin than at the nape.
        start = c.neck_from_latitude - 16.0 * np.cos(np.radians(lon) / 2) ** 2
        blend = _smoothstep(start, -80.0, lat)[..., None]
        t = np.radians(lon)
        depth = _smoothstep(c.neck_from_latitude, -90.0, lat)
        y_top = c.skull_centre[1] + c.skull_radii[1] * np.sin(np.radians(c.neck_from_latitude)) * 0.9
        neck = np.stack([
            c.neck_radius * np.sin(t),
            y_top + (c.neck_bottom_y - y_top) * depth,
            c.neck_centre_z + c.neck_radius * np.cos(t),
        ], -1)
        return surface * (1 - blend) + neck * blend


@dataclass
class _Mesh:
    vertices: np.ndarray
    faces: np.ndarray
    uv_coords: np.ndarray
    uv_faces: np.ndarray
    part: np.ndarray
    lon: np.ndarray  # per vertex, for region masks (eyes and cavity: their socket's position)
    lat: np.ndarray
    lower_lip_side: np.ndarray  # True where a vertex belongs with the jaw across the mouth cut
    skinning_weights: np.ndarray
    joint_regressor: np.ndarray
    shell_index: dict[tuple[int, int], int]  # (row, column) -> upper-side vertex
    lower_index: dict[int, int]  # column -> lower-lip duplicate on the mouth row


# UV islands: the shell takes the top 7/8 of the texture, eyes and mouth cavity the bottom strip.
_SHELL_UV_BOTTOM = 0.125


def _assemble(config: StandinConfig, shell: Shell) -> _Mesh:
    lons, lats = shell.longitudes, shell.latitudes
    n_lon, n_lat = len(lons), len(lats)
    mouth_row = int(np.argmin(np.abs(lats - config.mouth_latitude)))
    inside_mouth = np.abs(lons) < config.mouth_half_width - 1e-9

    grid_lon, grid_lat = np.meshgrid(lons, lats)
    vertices = [shell.points(grid_lon, grid_lat).reshape(-1, 3)]
    index = {(j, i): j * n_lon + i for j in range(n_lat) for i in range(n_lon)}
    lon_list = [grid_lon.ravel()]
    lat_list = [grid_lat.ravel()]
    count = n_lat * n_lon
    # The cut: mouth-row vertices strictly between the corners get a twin for the lower lip.
    lower = {}
    for i in np.flatnonzero(inside_mouth):
        lower[int(i)] = count
        count += 1
    vertices.append(vertices[0][[index[(mouth_row, i)] for i in lower]])
    lon_list.append(lons[list(lower)])
    lat_list.append(np.full(len(lower), config.mouth_latitude))
    south, north = count, count + 1
    vertices.append(shell.points(np.array([0.0, 0.0]), np.array([-90.0, 90.0])))
    lon_list.append(np.zeros(2))
    lat_list.append(np.array([-90.0, 90.0]))
    count += 2

    # UV: column i at u = i / n_lon (the crowded grid parameter, so the face gets more texels),
    # one extra column at u = 1 closes the seam at the back of the head.
    uv_rows = _SHELL_UV_BOTTOM + (1 - _SHELL_UV_BOTTOM) * (np.arange(n_lat) + 1) / (n_lat + 1)
    uv_coords = [np.stack(np.meshgrid(np.arange(n_lon + 1) / n_lon, uv_rows), -1).reshape(-1, 2)]
    uv_index = lambda j, i: j * (n_lon + 1) + i  # noqa: E731 - a local index formula reads best inline
    n_uv = n_lat * (n_lon + 1)

    faces, uv_faces = [], []
    for j in range(n_lat - 1):
        for i in range(n_lon):
            i2 = (i + 1) % n_lon

            def vert(row: int, col: int) -> int:
                # Faces below the mouth row take the lower lip's twin on the cut.
                if row == mouth_row and j == mouth_row - 1 and col in lower:
                    return lower[col]
                return index[(row, col)]

            a, b, c_, d = vert(j, i), vert(j, i2), vert(j + 1, i2), vert(j + 1, i)
            ua, ub, uc, ud = uv_index(j, i), uv_index(j, i + 1), uv_index(j + 1, i + 1), uv_index(j + 1, i)
            # Rows go up in latitude and columns to the subject's left, so (a, b, c) winds
            # counter-clockwise seen from outside: normals point out.
            faces += [(a, b, c_), (a, c_, d)]
            uv_faces += [(ua, ub, uc), (ua, uc, ud)]
    pole_uv = []
    for i in range(n_lon):
        i2 = (i + 1) % n_lon
        faces.append((south, index[(0, i2)], index[(0, i)]))
        uv_faces.append((n_uv + i, uv_index(0, i + 1), uv_index(0, i)))
        pole_uv.append(((i + 0.5) / n_lon, _SHELL_UV_BOTTOM))
    for i in range(n_lon):
        i2 = (i + 1) % n_lon
        faces.append((north, index[(n_lat - 1, i)], index[(n_lat - 1, i2)]))
        uv_faces.append((n_uv + n_lon + i, uv_index(n_lat - 1, i), uv_index(n_lat - 1, i + 1)))
        pole_uv.append(((i + 0.5) / n_lon, 1.0))
    uv_coords.append(np.array(pole_uv))
    n_uv += 2 * n_lon
    shell_vertices = np.concatenate(vertices)
    part = [np.full(count, Part.SKIN)]

    # Eyeballs sit in the sockets, their front eye_protrusion out of the skin.
    islands = []
    for k, (side, eye_part) in enumerate(((-1, Part.LEFT_EYE), (1, Part.RIGHT_EYE))):
        socket = shell.points(np.array(side * config.eye_longitude), np.array(config.eye_latitude))
        centre = socket + np.array([0.0, 0.0, config.eye_protrusion - config.eye_radius])
        islands.append((centre, (config.eye_radius,) * 3, config.eye_grid, eye_part,
                        (side * config.eye_longitude, config.eye_latitude), (k * 0.125, 0.0)))
    lip = shell.points(np.array(0.0), np.array(config.mouth_latitude))
    cavity_centre = lip - np.array([0.0, 0.0, config.mouth_cavity_radii[2] + 0.006])
    islands.append((cavity_centre, config.mouth_cavity_radii, config.mouth_cavity_grid, Part.MOUTH,
                    (0.0, config.mouth_latitude), (0.25, 0.0)))

    all_vertices = [shell_vertices]
    for centre, radii, grid, island_part, (socket_lon, socket_lat), uv_origin in islands:
        v, f, uv, uvf = _ellipsoid_island(centre, radii, grid)
        faces += [tuple(row) for row in f + count]
        uv_faces += [tuple(row) for row in uvf + n_uv]
        uv_coords.append(np.array(uv_origin) + uv * 0.125)
        all_vertices.append(v)
        part.append(np.full(len(v), island_part))
        lon_list.append(np.full(len(v), socket_lon))
        lat_list.append(np.full(len(v), socket_lat))
        count += len(v)
        n_uv += len(uv)

    vertices_all = np.concatenate(all_vertices)
    part_all = np.concatenate(part)
    lon_all, lat_all = np.concatenate(lon_list), np.concatenate(lat_list)
    lower_lip_side = np.zeros(count, dtype=bool)
    lower_lip_side[list(lower.values())] = True
    skin = part_all == Part.SKIN
    lower_lip_side |= skin & (lat_all < config.mouth_latitude)
    cavity = part_all == Part.MOUTH
    lower_lip_side |= cavity & (vertices_all[:, 1] < cavity_centre[1])

    weights = _skinning_weights(config, vertices_all, part_all, lon_all, lat_all, lower_lip_side, set(lower.values()))
    regressor = _joint_regressor(config, vertices_all, part_all, lat_all, skin)
    return _Mesh(
        vertices=vertices_all, faces=np.array(faces), uv_coords=np.concatenate(uv_coords), uv_faces=np.array(uv_faces),
        part=part_all, lon=lon_all, lat=lat_all, lower_lip_side=lower_lip_side, skinning_weights=weights,
        joint_regressor=regressor, shell_index=index, lower_index=lower,
    )


def _ellipsoid_island(centre: np.ndarray, radii: tuple[float, float, float], grid: tuple[int, int]):
    """A closed ellipsoid with its north pole facing +z: vertices, faces, UV coords in [0, 1], UV faces."""
    n_lon, n_lat = grid
    polar = np.pi * np.arange(1, n_lat + 1) / (n_lat + 1)  # angle from +z
    azimuth = 2 * np.pi * np.arange(n_lon) / n_lon
    pp, aa = np.meshgrid(polar, azimuth, indexing="ij")
    unit = np.stack([np.sin(pp) * np.cos(aa), np.sin(pp) * np.sin(aa), np.cos(pp)], -1).reshape(-1, 3)
    unit = np.concatenate([unit, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    vertices = centre + unit * np.array(radii)
    front, back = n_lat * n_lon, n_lat * n_lon + 1
    ring = lambda r, a: r * n_lon + a % n_lon  # noqa: E731
    uv = [np.stack([aa.ravel() / (2 * np.pi), 1 - pp.ravel() / np.pi], -1)]
    uv.append(np.array([[0.5, 1.0], [0.5, 0.0]]))
    faces, uv_faces = [], []
    for r in range(n_lat - 1):
        for a in range(n_lon):
            # Polar angle grows away from +z, azimuth counter-clockwise seen from +z: outward winding.
            faces += [(ring(r, a), ring(r + 1, a), ring(r + 1, a + 1)), (ring(r, a), ring(r + 1, a + 1), ring(r, a + 1))]
    for a in range(n_lon):
        faces.append((front, ring(0, a), ring(0, a + 1)))
        faces.append((back, ring(n_lat - 1, a + 1), ring(n_lat - 1, a)))
    # Islands are small and never seen across their seam, so UV faces reuse the vertex order.
    uv_faces = faces
    return vertices, np.array(faces), np.concatenate(uv), np.array(uv_faces)


def _skinning_weights(config, vertices, part, lon, lat, lower_lip_side, lip_twins) -> np.ndarray:
    """Jaw weights: everything below the mouth line on the lower face, fading out at the cheeks and neck."""
    m = config.mouth_latitude
    # Outside the mouth, the jaw's influence fades upwards across the cheeks ...
    band = _smoothstep(m + 6.0, m - 10.0, lat)
    # ... and the cut is hard: lower lip to the jaw, upper lip not.
    near_cut = _smoothstep(config.mouth_half_width + 10.0, config.mouth_half_width, np.abs(lon))
    hard = lower_lip_side.astype(np.float64)
    jaw = band * (1 - near_cut) + hard * near_cut
    jaw *= _smoothstep(85.0, 60.0, np.abs(lon))  # not behind the ears
    jaw *= _smoothstep(-88.0, -62.0, lat)  # nor the neck below the chin
    jaw[part == Part.MOUTH] = lower_lip_side[part == Part.MOUTH]
    jaw[list(lip_twins)] = 1.0
    jaw[(part == Part.LEFT_EYE) | (part == Part.RIGHT_EYE)] = 0.0
    jaw = np.round(jaw / config.weight_step) * config.weight_step
    weights = np.zeros((len(vertices), N_JOINTS))
    weights[:, Joint.JAW] = jaw
    weights[part == Part.LEFT_EYE, Joint.LEFT_EYE] = 1.0
    weights[part == Part.RIGHT_EYE, Joint.RIGHT_EYE] = 1.0
    # The head rides on the neck joint, the neck's lower half on the root (FLAME's arrangement).
    rest = 1.0 - weights.sum(1)
    on_root = np.round(rest * _smoothstep(-60.0, -85.0, lat) * (part == Part.SKIN) / config.weight_step) * config.weight_step
    weights[:, Joint.ROOT] = on_root
    weights[:, Joint.NECK] = rest - on_root
    return weights


def _joint_regressor(config, vertices, part, lat, skin) -> np.ndarray:
    """Each joint is the mean of a few vertices, so joints follow the identity like FLAME's."""
    regressor = np.zeros((N_JOINTS, len(vertices)))

    def mean_of(members: np.ndarray) -> np.ndarray:
        row = np.zeros(len(vertices))
        row[members] = 1.0 / len(members)
        return row

    rows = np.unique(lat[skin])
    root_ring = np.flatnonzero(skin & (lat == rows[np.argmin(np.abs(rows + 70.0))]))
    neck_ring = np.flatnonzero(skin & (lat == rows[np.argmin(np.abs(rows + 55.0))]))
    regressor[Joint.ROOT] = mean_of(root_ring)
    regressor[Joint.NECK] = mean_of(neck_ring)
    # The jaw hinge: the two skin points nearest the hinge on either side of the head.
    y_hinge, z_hinge = config.jaw_hinge
    sides = []
    for sign in (-1, 1):
        target = np.array([sign * config.skull_radii[0], y_hinge, z_hinge])
        distance = np.linalg.norm(vertices - target, axis=1) + np.where(skin, 0.0, np.inf)
        sides.append(int(np.argmin(distance)))
    regressor[Joint.JAW] = mean_of(np.array(sides))
    regressor[Joint.LEFT_EYE] = mean_of(np.flatnonzero(part == Part.LEFT_EYE))
    regressor[Joint.RIGHT_EYE] = mean_of(np.flatnonzero(part == Part.RIGHT_EYE))
    return regressor


def _socket_mean(field: np.ndarray, mesh: _Mesh) -> np.ndarray:
    """Move eyes and the mouth cavity rigidly with the skin around them, so they stay seated."""
    out = field.copy()
    skin = mesh.part == Part.SKIN
    for island in (Part.LEFT_EYE, Part.RIGHT_EYE, Part.MOUTH):
        members = mesh.part == island
        lon0, lat0 = mesh.lon[members][0], mesh.lat[members][0]
        around = skin & ((mesh.lon - lon0) ** 2 + (mesh.lat - lat0) ** 2 < 10.0**2)
        out[members] = field[around].mean(0)
    return out


def _identity_basis(config: StandinConfig, mesh: _Mesh, rng: np.random.Generator) -> np.ndarray:
    """N_SHAPE smooth, orthogonal identity directions, with decreasing spread like a PCA basis.

    Each raw direction is a random mix of Gaussian bumps on the skin (wide ones first, narrower
    later), pushing along the skull's outward direction with a little sideways drift.
    """
    vertices = mesh.vertices
    centre = np.array(config.skull_centre)
    outward = (vertices - centre) / np.array(config.skull_radii) ** 2
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    skin = vertices[mesh.part == Part.SKIN]
    centres = skin[rng.choice(len(skin), config.n_shape_centres, replace=False)]
    mirror = np.array([-1.0, 1.0, 1.0])
    d2 = ((vertices[:, None] - centres[None]) ** 2).sum(-1)
    d2_mirrored = ((vertices[:, None] * mirror - centres[None]) ** 2).sum(-1)
    raw = np.zeros((len(vertices), 3, N_SHAPE))
    for k in range(N_SHAPE):
        width = 0.09 * (1 + k) ** -0.45  # metres: head-wide changes first, local ones later
        weights = rng.normal(size=config.n_shape_centres)
        bumps = np.exp(-0.5 * d2 / width**2) @ weights
        drift = rng.normal(0.0, 0.25, 3)
        if k % SHAPE_ASYMMETRIC_EVERY:  # faces are mostly mirror-symmetric, so most components are too
            bumps = (bumps + np.exp(-0.5 * d2_mirrored / width**2) @ weights) / 2
            drift[0] = 0.0
        raw[:, :, k] = bumps[:, None] * (outward + drift)
    if N_SHAPE > 3:  # the first three are the head's proportions: width, height, depth
        for axis in range(3):
            raw[:, :, axis] = 0.0
            raw[:, axis, axis] = vertices[:, axis] - centre[axis]
    raw = _socket_mean(raw, mesh)
    flat = raw.reshape(-1, N_SHAPE)
    q, r = np.linalg.qr(flat)
    q *= np.sign(np.diag(r))  # a fixed sign per component, independent of the LAPACK build
    rms = np.sqrt(len(vertices))  # unit-norm columns -> 1 metre RMS per vertex times this factor
    sigma = config.shape_sigma_mm * 1e-3 * (1 + np.arange(N_SHAPE)) ** -config.shape_decay
    return (q * rms * sigma).reshape(len(vertices), 3, N_SHAPE)


def _expression_basis(config: StandinConfig, mesh: _Mesh, rng: np.random.Generator) -> np.ndarray:
    """N_EXPRESSION directions, each confined to the mouth, cheeks, brows or eyes.

    The first ones are named movements (ordered as in EXPRESSION_NAMES); the rest are random
    smooth deformations inside the same regions, smaller, like a PCA basis's tail.
    """
    lon, lat = mesh.lon, mesh.lat
    m, w = config.mouth_latitude, config.mouth_half_width
    ex, ey = config.eye_longitude, config.eye_latitude
    skin = (mesh.part == Part.SKIN).astype(np.float64)
    low = mesh.lower_lip_side.astype(np.float64)
    up = 1 - low
    side = np.sign(lon)
    mm = 1e-3
    lips = _bump(lon, lat, (0.0, m), (w + 6.0, 9.0)) * skin
    corners = sum(_bump(lon, lat, (s * w, m), (9.0, 8.0)) for s in (-1, 1)) * skin
    cheeks = sum(_bump(lon, lat, (s * (w + 16.0), m + 12.0), (16.0, 14.0)) for s in (-1, 1)) * skin
    brows = sum(_bump(lon, lat, (s * ex, ey + 9.0), (16.0, 7.0)) for s in (-1, 1)) * skin
    inner_brows = sum(_bump(lon, lat, (s * 7.0, ey + 8.0), (8.0, 6.0)) for s in (-1, 1)) * skin
    lids = [_bump(lon, lat, (s * ex, ey + 2.0), (9.0, 6.0)) * skin for s in (-1, 1)]
    lower_lids = [_bump(lon, lat, (s * ex, ey - 5.0), (9.0, 4.0)) * skin for s in (-1, 1)]
    nose = _bump(lon, lat, (0.0, -12.0), (10.0, 8.0)) * skin
    chin = _bump(lon, lat, (0.0, m - 10.0), (14.0, 8.0)) * skin

    def move(weight: np.ndarray, x, y, z) -> np.ndarray:
        """Displacement weight * (x, y, z) millimetres per vertex (x, y, z scalars or per-vertex)."""
        direction = np.stack([np.broadcast_to(np.asarray(a, dtype=np.float64), lon.shape) for a in (x, y, z)], -1)
        return weight[:, None] * direction * mm

    named = [
        move(lips, 0, 3.0 * up - 3.0 * low, 0),  # lips part
        move(corners, 2.0 * side, 2.5, -1.5) + move(cheeks, 0, 1.0, 0.6),  # smile
        move(lips, -2.5 * np.clip(lon / (w + 6.0), -1, 1), 0, 4.0),  # pucker
        move(corners, 3.0 * side, 0, -0.5),  # lip stretch
        move(lips * up, 0, 2.5, 0.8),  # upper lip raise
        move(lips * low, 0, -2.5, 0.8),  # lower lip depress
        move(lips, 0, -1.2 * up + 1.2 * low, -1.5),  # lips press
        move(lips + corners, 2.5, 0, 0),  # mouth sideways
        move(corners, 0, -2.5, -0.5),  # corners down
        move(cheeks, 1.5 * side, 0, 3.0),  # cheeks puff
        move(cheeks, 0, 2.5, 1.0),  # cheeks raise
        move(brows, 0, 4.0, 0.5),  # brows raise
        move(brows + inner_brows, -1.5 * side, -2.5, 1.0),  # brows lower (frown)
        move(inner_brows, 0, 3.0, 0),  # inner brows raise
        move(lids[0] + lids[1], 0, -1.5, 7.0),  # eyes close: the lids come forward over the eyeballs
        move(lower_lids[0] + lower_lids[1], 0, 2.0, 3.0),  # squint
        move(lids[0], 0, -1.5, 7.0),  # blink, image-left eye
        move(lids[1], 0, -1.5, 7.0),  # blink, image-right eye
        move(nose, 0, 1.5, -1.0),  # nose wrinkle
        move(chin, 0, 2.0, 1.5),  # chin raise
    ]
    regions = [lips + corners, cheeks, brows + inner_brows, lids[0] + lids[1] + lower_lids[0] + lower_lids[1]]
    basis = np.zeros((len(lon), 3, N_EXPRESSION))
    gains = dict(config.expression_gains)
    unknown = set(gains) - set(EXPRESSION_NAMES)
    if unknown:
        raise ValueError(f"StandinConfig.expression_gains: {sorted(unknown)} are not in EXPRESSION_NAMES")
    for k, component in enumerate(named):
        basis[:, :, k] = component * gains.get(EXPRESSION_NAMES[k], 1.0)
    for k in range(len(named), N_EXPRESSION):
        region = regions[k % len(regions)]
        wobble = np.sin(np.radians(lon) * rng.uniform(4, 10) + rng.uniform(0, 2 * np.pi))
        wobble = wobble * np.cos(np.radians(lat) * rng.uniform(4, 10) + rng.uniform(0, 2 * np.pi))
        component = (region * wobble)[:, None] * rng.normal(size=3)
        if config.expression_tail_peak_mm is None:  # v1: the size left to the random direction
            basis[:, :, k] = component * 1.5 * mm * (1 + k - len(named)) ** -0.3
        else:
            peak = config.expression_tail_peak_mm * mm * (1 + k - len(named)) ** -config.expression_tail_decay
            basis[:, :, k] = component * peak / np.linalg.norm(component, axis=1).max()
    return basis  # zero on the eyeballs and the mouth cavity: the masks above are skin only




def _albedo(config: StandinConfig, mesh: _Mesh, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Mean colours (skin, lips, brows, hair, eyes, mouth) and N_ALBEDO smooth variations."""
    lon, lat = mesh.lon, mesh.lat
    m, w = config.mouth_latitude, config.mouth_half_width
    skin_part = mesh.part == Part.SKIN
    mean = np.tile([0.78, 0.58, 0.48], (len(lon), 1))
    lips = (_bump(lon, lat, (0.0, m), (w + 1.0, 6.0)) * skin_part)[:, None]
    brows = (sum(_bump(lon, lat, (s * config.eye_longitude, config.eye_latitude + 9.5), (11.0, 2.6))
                 for s in (-1, 1)) * skin_part)[:, None]
    sockets = (sum(_bump(lon, lat, (s * config.eye_longitude, config.eye_latitude), (9.0, 6.0))
                   for s in (-1, 1)) * skin_part)[:, None]
    # Hair covers the top and back of the head, with a hairline above the brows.
    hairline = 36.0 - 52.0 * _smoothstep(35.0, 170.0, np.abs(lon))
    hair = (_smoothstep(hairline - 4.0, hairline + 4.0, lat) * skin_part)[:, None]
    mean = mean * (1 - lips) + np.array([0.62, 0.30, 0.30]) * lips
    mean = mean * (1 - sockets * 0.25)
    mean = mean * (1 - brows) + np.array([0.22, 0.15, 0.11]) * brows
    mean = mean * (1 - hair) + np.array([0.20, 0.13, 0.09]) * hair
    eyes = (mesh.part == Part.LEFT_EYE) | (mesh.part == Part.RIGHT_EYE)
    # Eyeballs: white, with an iris and pupil on the front pole (islands face +z).
    z_front = np.zeros(len(lon))
    for eye_part in (Part.LEFT_EYE, Part.RIGHT_EYE):
        members = mesh.part == eye_part
        centre = mesh.vertices[members].mean(0)
        z_front[members] = (mesh.vertices[members, 2] - centre[2]) / config.eye_radius
    iris = (eyes & (z_front > 0.92))[:, None]
    pupil = (eyes & (z_front > 0.97))[:, None]
    mean = np.where(eyes[:, None], np.array([0.88, 0.87, 0.84]), mean)
    mean = np.where(iris, np.array([0.30, 0.20, 0.12]), mean)
    mean = np.where(pupil, np.array([0.04, 0.03, 0.03]), mean)
    mean[mesh.part == Part.MOUTH] = [0.28, 0.07, 0.07]

    basis = np.zeros((len(lon), 3, N_ALBEDO))
    s = config.albedo_sigma
    skinish = (skin_part[:, None] * (1 - hair) * (1 - brows))
    basis[:, :, 0] = skinish * np.array([1.0, 0.85, 0.75]) * 1.6 * s  # lighter or darker skin
    basis[:, :, 1] = skinish * np.array([0.6, -0.3, -0.3]) * s  # redder
    basis[:, :, 2] = skinish * np.array([0.3, 0.3, -0.6]) * s  # yellower
    basis[:, :, 3] = (hair + brows) * np.array([1.0, 0.8, 0.6]) * 1.5 * s  # hair and brow colour
    basis[:, :, 4] = lips * np.array([0.8, 0.0, 0.1]) * s  # lip colour
    basis[:, :, 5] = iris * np.array([0.5, 0.6, 0.7]) * 2 * s  # iris colour
    vertices = mesh.vertices
    centres = vertices[skin_part][rng.choice(int(skin_part.sum()), 32, replace=False)]
    for k in range(6, N_ALBEDO):
        width = 0.05 * (1 + k - 6) ** -0.4
        d2 = ((vertices[:, None] - centres[None]) ** 2).sum(-1)
        blotches = np.exp(-0.5 * d2 / width**2) @ rng.normal(size=len(centres))
        blotches /= max(np.abs(blotches).max(), 1e-12)
        # Mostly lighter or darker, a little tinted: skin varies far more in brightness than in hue.
        colour = 1.0 + rng.normal(0, 0.3, 3)
        basis[:, :, k] = (blotches * skin_part)[:, None] * colour * s * (1 + k - 6) ** -0.5
    return mean, basis


def _landmarks68(config: StandinConfig, shell: Shell, mesh: _Mesh) -> tuple[np.ndarray, np.ndarray]:
    """The iBUG 68 points on the skin, as barycentric points of grid faces.

    Each point is placed at a (longitude, latitude) on the shell; the weights are the barycentric
    coordinates of that spot in its grid triangle. Points of the lower inner lip use the lower
    lip's twins on the cut, so they part from the upper lip when the jaw opens.
    """
    m, w = config.mouth_latitude, config.mouth_half_width
    ex, ey = config.eye_longitude, config.eye_latitude
    points: list[tuple[float, float, bool]] = []  # (lon, lat, on the lower lip's side of the cut)
    # 0-16: the jaw line, from the image-left ear round the chin to the image-right ear.
    for a in np.linspace(-1, 1, 17):
        ear, chin = -5.0, m - 22.0
        points.append((78.0 * np.sin(a * np.pi / 2), ear + (chin - ear) * np.cos(a * np.pi / 2), True))
    # 17-26: brows, outer to inner on the image-left, then inner to outer on the image-right.
    for s in (-1, 1):
        for t in np.linspace(-1.0, 1.0, 5):  # along the brow, image-left end first
            points.append((s * ex + 9.0 * t, ey + 9.5 + 1.5 * (1 - t * t), False))
    # 27-30: nose bridge down to the tip; 31-35: the nose's base, image-left to image-right.
    for lat in np.linspace(ey, -10.0, 4):
        points.append((0.0, float(lat), False))
    for lon in np.linspace(-7.0, 7.0, 5):
        points.append((float(lon), -14.5 + 1.5 * (1 - (lon / 7.0) ** 2), False))
    # 36-47: eyes, each from its outer corner clockwise in the image (as iBUG).
    for s in (-1, 1):
        for angle in np.radians([0, 60, 120, 180, 240, 300]):
            dx, dy = 6.5 * np.cos(angle), 3.6 * np.sin(angle)
            points.append((s * ex - dx, ey + dy, False))
    # 48-59: outer lip line, from the image-left corner along the upper lip, back along the lower.
    upper_outer = [(-w, m), (-0.6 * w, m + 3.5), (-0.2 * w, m + 4.5), (0.0, m + 4.0), (0.2 * w, m + 4.5),
                   (0.6 * w, m + 3.5), (w, m)]
    lower_outer = [(0.6 * w, m - 4.5), (0.2 * w, m - 5.5), (0.0, m - 5.5), (-0.2 * w, m - 5.5), (-0.6 * w, m - 4.5)]
    points += [(lo, la, la < m) for lo, la in upper_outer + lower_outer]
    # 60-67: inner lip line on the cut: corner, upper inner lip, corner, lower inner lip.
    inner = 0.55 * w
    points.append((-w, m, False))
    points += [(lo, m, False) for lo in (-inner, 0.0, inner)]
    points.append((w, m, False))
    points += [(lo, m, True) for lo in (inner, 0.0, -inner)]

    index = np.zeros((len(points), 3), dtype=np.int64)
    weights = np.zeros((len(points), 3))
    for k, (lon, lat, lower_side) in enumerate(points):
        index[k], weights[k] = _grid_barycentric(config, shell, mesh, lon, lat, lower_side)
    return index, weights


def _grid_barycentric(config, shell: Shell, mesh: _Mesh, lon: float, lat: float, lower_side: bool):
    """Vertices and barycentric weights of the grid triangle containing (lon, lat)."""
    lons, lats = shell.longitudes, shell.latitudes
    mouth_row = int(np.argmin(np.abs(lats - config.mouth_latitude)))
    i = int(np.searchsorted(lons, lon, side="right") - 1)
    j = int(np.searchsorted(lats, lat, side="right") - 1)
    if lat == config.mouth_latitude:
        j = mouth_row - 1 if lower_side else mouth_row  # on the cut: the triangle on the wanted side
    i2 = (i + 1) % len(lons)
    s = (lon - lons[i]) / (lons[i2] - lons[i] if i2 else 360.0 + lons[0] - lons[i])
    t = (lat - lats[j]) / (lats[j + 1] - lats[j])

    def vert(row: int, col: int) -> int:
        if row == mouth_row and j == mouth_row - 1 and col in mesh.lower_index:
            return mesh.lower_index[col]
        return mesh.shell_index[(row, col)]

    a, b, c, d = vert(j, i), vert(j, i2), vert(j + 1, i2), vert(j + 1, i)
    # The grid cell (a, b, c, d) is split along a-c, as the faces are.
    if s >= t:
        return (a, b, c), (1 - s, s - t, t)
    return (a, c, d), (1 - t, s, t - s)
