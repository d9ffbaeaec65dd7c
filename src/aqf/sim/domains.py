"""Visual domains: ``train``, the held-out ``shifted`` domain (stand-in for the real-scene test) and
``randomized`` (broad appearance for the vision tower's pretraining).

A domain fixes the *sets* that scenes draw from: floor and wall textures, object colour palette,
lighting ranges, camera height / field-of-view jitter, sensor noise and blur, which shape variants
(instances) of each object category appear, and which layout seeds are used. ``shifted`` shares
none of its textures, palette entries, object variants or layout seeds with ``train``, so a policy
trained on ``train`` meets every one of them for the first time. ``sample_visual_params`` turns a
domain and a seed into the concrete values of one scene (pure function of its arguments).

``randomized`` stands in for the breadth of a real vision encoder's pretraining images: 32 floor
and 32 wall textures and 48 object colours drawn once from a fixed seed, lighting, camera and
sensor ranges that span both other domains. It keeps the training domain's object instances
(shape variants) and layout seeds, and shares no texture or palette entry with ``shifted``, so
a tower pretrained on it has seen many looks but none of the shifted domain's
(docs/results/tower-shift).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqf.errors import ConfigError, check_choice

DOMAIN_NAMES = ("train", "shifted", "randomized")


@dataclass(frozen=True)
class TextureSpec:
    """A MuJoCo builtin 2-D texture (procedural, no image files)."""

    name: str
    builtin: str  # "checker" | "gradient" | "flat"
    mark: str  # "none" | "edge" | "cross" | "random"
    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float]
    markrgb: tuple[float, float, float]
    random: float  # fraction of random dots when mark == "random"
    repeat: float  # texture repeats per metre

    def key(self) -> tuple:
        """Everything that determines the pixels (used to prove domains never share a texture)."""
        return (self.builtin, self.mark, self.rgb1, self.rgb2, self.markrgb, self.random, self.repeat)


@dataclass(frozen=True)
class DomainSpec:
    name: str
    layout_parity: int  # layout seeds are 2*i + parity
    floor_textures: tuple[TextureSpec, ...]
    wall_textures: tuple[TextureSpec, ...]
    palette: tuple[tuple[str, tuple[float, float, float]], ...]
    object_variants: tuple[int, ...]  # shape variants of every category used in this domain
    light_intensity: tuple[float, float]
    light_tints: tuple[tuple[float, float, float], ...]
    ambient: tuple[float, float]
    camera_height_jitter: tuple[float, float]  # |offset| range in metres, sign random
    hfov_jitter_deg: tuple[float, float]  # |offset| range in degrees, sign random
    noise_std: tuple[float, float]  # Gaussian pixel noise, in 0..255 units
    blur_prob: float  # chance of a box blur (kernel 3 or 5)


def _t(name, builtin, mark, rgb1, rgb2, markrgb=(0.0, 0.0, 0.0), random=0.0, repeat=1.0) -> TextureSpec:
    return TextureSpec(name, builtin, mark, tuple(rgb1), tuple(rgb2), tuple(markrgb), random, repeat)


TRAIN = DomainSpec(
    name="train",
    layout_parity=0,
    floor_textures=(
        _t("oak_planks", "checker", "edge", (0.62, 0.45, 0.28), (0.58, 0.41, 0.25), (0.40, 0.28, 0.16), repeat=2.0),
        _t("grey_tiles", "checker", "edge", (0.72, 0.72, 0.70), (0.68, 0.68, 0.66), (0.45, 0.45, 0.45), repeat=2.5),
        _t(
            "beige_carpet",
            "flat",
            "random",
            (0.76, 0.70, 0.58),
            (0.76, 0.70, 0.58),
            (0.66, 0.60, 0.50),
            random=0.08,
            repeat=4.0,
        ),
        _t("terracotta", "checker", "edge", (0.66, 0.38, 0.26), (0.62, 0.35, 0.24), (0.50, 0.30, 0.22), repeat=2.0),
    ),
    wall_textures=(
        _t("white_paint", "flat", "none", (0.88, 0.88, 0.86), (0.88, 0.88, 0.86)),
        _t("cream_paint", "flat", "none", (0.90, 0.85, 0.74), (0.90, 0.85, 0.74)),
        _t("pale_blue_paint", "flat", "none", (0.72, 0.80, 0.88), (0.72, 0.80, 0.88)),
        _t("sage_paint", "gradient", "none", (0.70, 0.78, 0.66), (0.62, 0.70, 0.58)),
    ),
    palette=(
        ("white", (0.92, 0.92, 0.92)),
        ("black", (0.10, 0.10, 0.10)),
        ("walnut", (0.40, 0.26, 0.15)),
        ("oak", (0.70, 0.55, 0.35)),
        ("red", (0.75, 0.15, 0.12)),
        ("navy", (0.12, 0.18, 0.45)),
        ("grey", (0.50, 0.50, 0.52)),
        ("olive", (0.45, 0.48, 0.20)),
        ("teal", (0.10, 0.50, 0.50)),
        ("mustard", (0.85, 0.65, 0.15)),
        ("burgundy", (0.45, 0.08, 0.15)),
        ("beige", (0.82, 0.76, 0.62)),
    ),
    object_variants=(0, 1),
    light_intensity=(0.55, 0.75),
    light_tints=((1.0, 1.0, 1.0), (1.0, 0.97, 0.92)),
    ambient=(0.30, 0.40),
    camera_height_jitter=(0.0, 0.02),
    hfov_jitter_deg=(0.0, 1.0),
    noise_std=(0.0, 0.0),
    blur_prob=0.0,
)

SHIFTED = DomainSpec(
    name="shifted",
    layout_parity=1,
    floor_textures=(
        _t("dark_slate", "checker", "cross", (0.25, 0.27, 0.30), (0.20, 0.22, 0.25), (0.12, 0.12, 0.14), repeat=1.5),
        _t("birch_parquet", "checker", "edge", (0.86, 0.78, 0.62), (0.78, 0.68, 0.50), (0.60, 0.52, 0.40), repeat=3.5),
        _t(
            "speckled_lino",
            "flat",
            "random",
            (0.55, 0.62, 0.58),
            (0.55, 0.62, 0.58),
            (0.85, 0.85, 0.85),
            random=0.15,
            repeat=5.0,
        ),
        _t(
            "red_brick_floor", "checker", "edge", (0.52, 0.20, 0.16), (0.44, 0.17, 0.14), (0.70, 0.66, 0.60), repeat=3.0
        ),
    ),
    wall_textures=(
        _t(
            "concrete",
            "flat",
            "random",
            (0.60, 0.60, 0.58),
            (0.60, 0.60, 0.58),
            (0.48, 0.48, 0.47),
            random=0.25,
            repeat=3.0,
        ),
        _t("striped_wallpaper", "checker", "none", (0.80, 0.74, 0.80), (0.70, 0.62, 0.72), repeat=4.0),
        _t("wood_panel", "gradient", "edge", (0.55, 0.40, 0.26), (0.44, 0.30, 0.18), (0.30, 0.20, 0.12), repeat=1.5),
        _t("mint_paint", "flat", "none", (0.66, 0.90, 0.80), (0.66, 0.90, 0.80)),
    ),
    palette=(
        ("silver", (0.72, 0.74, 0.78)),
        ("charcoal", (0.22, 0.22, 0.24)),
        ("cherry", (0.55, 0.18, 0.14)),
        ("maple", (0.86, 0.70, 0.48)),
        ("orange", (0.95, 0.45, 0.10)),
        ("sky", (0.45, 0.70, 0.95)),
        ("lilac", (0.70, 0.55, 0.85)),
        ("forest", (0.12, 0.35, 0.16)),
        ("coral", (0.95, 0.50, 0.45)),
        ("lemon", (0.95, 0.92, 0.35)),
        ("plum", (0.35, 0.12, 0.35)),
        ("sand", (0.86, 0.80, 0.55)),
    ),
    object_variants=(2, 3),
    light_intensity=(0.35, 1.00),
    light_tints=((1.0, 0.85, 0.65), (0.80, 0.88, 1.0), (1.0, 0.92, 0.80)),
    ambient=(0.15, 0.50),
    camera_height_jitter=(0.06, 0.15),
    hfov_jitter_deg=(3.0, 8.0),
    noise_std=(3.0, 8.0),
    blur_prob=0.5,
)


def _randomized_domain(seed: int = 20261224) -> DomainSpec:
    """The ``randomized`` domain (module docstring); a pure function of ``seed``."""
    rng = np.random.default_rng(seed)
    named = TRAIN.palette + SHIFTED.palette
    taken = {
        t.key() for t in TRAIN.floor_textures + TRAIN.wall_textures + SHIFTED.floor_textures + SHIFTED.wall_textures
    }

    def colour(lo: float = 0.08, hi: float = 0.95) -> tuple[float, float, float]:
        return tuple(round(float(v), 3) for v in rng.uniform(lo, hi, 3))

    def textures(kind: str, n: int) -> tuple[TextureSpec, ...]:
        out = []
        while len(out) < n:
            builtin = str(rng.choice(["checker", "flat", "gradient"]))
            mark = str(rng.choice(["none", "edge", "cross", "random"])) if builtin != "gradient" else "none"
            rgb1 = colour()
            # a second colour near the first (a pattern) or anywhere (a bold one), as the named ones
            rgb2 = tuple(round(float(np.clip(v * rng.uniform(0.75, 1.0), 0, 1)), 3) for v in rgb1)
            if rng.random() < 0.3:
                rgb2 = colour()
            t = _t(
                f"random_{kind}_{len(out):02d}",
                builtin,
                mark,
                rgb1,
                rgb2,
                colour(0.05, 0.9),
                random=round(float(rng.uniform(0.05, 0.3)), 3) if mark == "random" else 0.0,
                repeat=round(float(rng.uniform(1.0, 5.0)), 2),
            )
            if t.key() not in taken:
                out.append(t)
                taken.add(t.key())
        return tuple(out)

    named_rgb = {c for _, c in named}
    palette = []
    while len(palette) < 48:
        rgb = colour(0.05, 0.97)
        if rgb in named_rgb:
            continue
        # named after the nearest named colour, so instructions use words the grammar knows
        name = min(named, key=lambda nc: sum((a - b) ** 2 for a, b in zip(nc[1], rgb, strict=True)))[0]
        palette.append((name, rgb))
    tints = tuple(tuple(round(float(v), 3) for v in rng.uniform(0.75, 1.0, 3)) for _ in range(8))
    return DomainSpec(
        name="randomized",
        layout_parity=TRAIN.layout_parity,  # the training domain's layouts, in other looks
        floor_textures=textures("floor", 32),
        wall_textures=textures("wall", 32),
        palette=tuple(palette),
        object_variants=TRAIN.object_variants,
        light_intensity=(0.3, 1.05),
        light_tints=((1.0, 1.0, 1.0), *tints),
        ambient=(0.1, 0.55),
        camera_height_jitter=(0.0, 0.15),
        hfov_jitter_deg=(0.0, 8.0),
        noise_std=(0.0, 8.0),
        blur_prob=0.5,
    )


RANDOMIZED = _randomized_domain()

DOMAINS = {"train": TRAIN, "shifted": SHIFTED, "randomized": RANDOMIZED}


def get_domain(name: str) -> DomainSpec:
    return DOMAINS[check_choice("domain", name, DOMAIN_NAMES)]


def layout_seed(domain: str, index: int) -> int:
    """The ``index``-th layout seed of a domain; the two domains' seeds are disjoint by parity."""
    if index < 0:
        raise ConfigError(f"scene index must be >= 0, got {index}")
    return 2 * int(index) + get_domain(domain).layout_parity


def check_layout_seed(domain: str, seed: int) -> None:
    if seed % 2 != get_domain(domain).layout_parity:
        raise ConfigError(
            f"layout seed {seed} belongs to the other domain than '{domain}' (train uses even seeds, shifted odd ones)"
        )


@dataclass(frozen=True)
class VisualParams:
    """Concrete look of one scene, drawn from a domain."""

    domain: str
    floor_textures: tuple[TextureSpec, ...]  # one per room
    wall_texture: TextureSpec
    light_dir: tuple[float, float, float]
    light_rgb: tuple[float, float, float]
    ambient: float
    camera_height_offset: float
    hfov_offset_deg: float
    noise_std: float
    blur_kernel: int  # 1 = no blur
    room_styles: tuple["RoomStyle", ...] = ()  # rooms restyled by a scenario (a visual transition)


@dataclass(frozen=True)
class RoomStyle:
    """One room drawn with another domain's look: its floor and the inner faces of its walls get that
    domain's textures, and a light of that domain's tint hangs from its ceiling."""

    room: int
    domain: str
    floor_texture: TextureSpec
    wall_texture: TextureSpec
    light_rgb: tuple[float, float, float]


def room_style(room: int, domain: str, seed: int) -> RoomStyle:
    """A room's look drawn from ``domain`` (pure function of its arguments)."""
    spec = get_domain(domain)
    rng = np.random.default_rng([int(seed), 104729, spec.layout_parity])
    tint = np.array(spec.light_tints[int(rng.integers(len(spec.light_tints)))])
    return RoomStyle(
        int(room),
        domain,
        spec.floor_textures[int(rng.integers(len(spec.floor_textures)))],
        spec.wall_textures[int(rng.integers(len(spec.wall_textures)))],
        tuple(float(v) for v in tint * rng.uniform(*spec.light_intensity)),
    )


def _jitter(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    mag = rng.uniform(*lo_hi) if lo_hi[1] > 0 else 0.0
    return float(mag if rng.random() < 0.5 else -mag)


def sample_visual_params(domain: str, seed: int, n_rooms: int) -> VisualParams:
    """Draws the look of a scene (pure function of domain, seed and room count)."""
    spec = get_domain(domain)
    rng = np.random.default_rng([seed, 7919, spec.layout_parity])
    floors = tuple(spec.floor_textures[int(i)] for i in rng.integers(0, len(spec.floor_textures), n_rooms))
    wall = spec.wall_textures[int(rng.integers(len(spec.wall_textures)))]
    azim = rng.uniform(0, 2 * np.pi)
    elev = rng.uniform(np.deg2rad(50), np.deg2rad(80))
    direction = (float(np.cos(elev) * np.cos(azim)), float(np.cos(elev) * np.sin(azim)), float(-np.sin(elev)))
    tint = np.array(spec.light_tints[int(rng.integers(len(spec.light_tints)))])
    rgb = tuple(float(v) for v in tint * rng.uniform(*spec.light_intensity))
    blur = int(rng.choice([3, 5])) if rng.random() < spec.blur_prob else 1
    return VisualParams(
        domain=domain,
        floor_textures=floors,
        wall_texture=wall,
        light_dir=direction,
        light_rgb=rgb,
        ambient=float(rng.uniform(*spec.ambient)),
        camera_height_offset=_jitter(rng, spec.camera_height_jitter),
        hfov_offset_deg=_jitter(rng, spec.hfov_jitter_deg),
        noise_std=float(rng.uniform(*spec.noise_std)) if spec.noise_std[1] > 0 else 0.0,
        blur_kernel=blur,
    )
