"""Environment names and task families, without importing gymnax.

The config resolves presets by family (a MinAtar game or a classic-control
task) before anything is built, so the name table lives apart from
:mod:`lfjax.envs`, which builds the environments.
"""

from __future__ import annotations

from lfjax.errors import ConfigError

GYMNASIUM_PREFIX = "gymnasium:"  # env=gymnasium:<id>: a Gymnasium env stepped on the host (lfjax.host_env)

SHORT_NAMES = {
    "breakout": "Breakout-MinAtar",
    "asterix": "Asterix-MinAtar",
    "freeway": "Freeway-MinAtar",
    "space_invaders": "SpaceInvaders-MinAtar",
    "seaquest": "Seaquest-MinAtar",
    "cartpole": "CartPole-v1",
    "acrobot": "Acrobot-v1",
    "mountain_car": "MountainCar-v0",
    # gymnax has no Box2D: stepped on the host (lfjax.host_env), with the [gymnasium] extra
    "lunar_lander": GYMNASIUM_PREFIX + "LunarLander-v3",
}
GYMNAX_IDS = {v: v for v in SHORT_NAMES.values() if not v.startswith(GYMNASIUM_PREFIX)}
FAMILIES = ("minatar", "classic")


def is_gymnasium(name: str) -> bool:
    """Stepped on the host: ``gymnasium:<id>``, or a short name for one (``lunar_lander``)."""
    return isinstance(name, str) and SHORT_NAMES.get(name, name).startswith(GYMNASIUM_PREFIX)


def resolve_env_name(name: str) -> str:
    """Short name -> its id; a gymnax id or ``gymnasium:<id>`` as given; :class:`ConfigError` otherwise."""
    if isinstance(name, str) and name.startswith(GYMNASIUM_PREFIX):
        if not name[len(GYMNASIUM_PREFIX) :].strip():
            raise ConfigError(
                f"env={name!r}: give a Gymnasium id after 'gymnasium:', e.g. env=gymnasium:LunarLander-v3"
            )
        return name
    if name in SHORT_NAMES:
        return SHORT_NAMES[name]
    if name in GYMNAX_IDS:
        return name
    raise ConfigError(
        f"env={name!r} is not accepted; choose one of: {', '.join(SHORT_NAMES)} "
        f"(or a gymnax id: {', '.join(GYMNAX_IDS)}; or gymnasium:<id>, e.g. gymnasium:LunarLander-v3)"
    )


def numpy_minatar_id(game: str) -> str:
    """The original numpy MinAtar's Gymnasium id of a gymnax MinAtar short name
    (``breakout`` -> ``gymnasium:MinAtar/Breakout-v1``; the ``[gymnasium]`` extra)."""
    gid = SHORT_NAMES.get(game, "")
    if not gid.endswith("-MinAtar"):
        minatar = [k for k, v in SHORT_NAMES.items() if v.endswith("-MinAtar")]
        raise ConfigError(f"{game!r} is not a MinAtar game; accepted: {', '.join(minatar)}")
    return GYMNASIUM_PREFIX + "MinAtar/" + gid.removesuffix("-MinAtar") + "-v1"


def env_family(name: str) -> str:
    """``minatar`` or ``classic``: which family's preset a run gets (``gymnasium:MinAtar/...``: minatar)."""
    gid = resolve_env_name(name)
    if gid.startswith(GYMNASIUM_PREFIX):
        return "minatar" if gid[len(GYMNASIUM_PREFIX) :].startswith("MinAtar/") else "classic"
    return "minatar" if gid.endswith("-MinAtar") else "classic"
