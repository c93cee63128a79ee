"""The paper's numbers (DESIGN 1.5: read off its figures, approximate)."""

# game -> (AD, the paper's DQN, the MinAtar paper's DQN); MinAtar at 5M steps, 10 seeds.
MINATAR = {
    "freeway": (57.0, 56.0, 50.0),
    "breakout": (28.0, 33.0, 10.0),
    "seaquest": (43.0, 47.0, 20.0),
    "asterix": (22.0, 17.0, 17.0),
    "space_invaders": (138.0, 220.0, 43.0),
}

# game -> AD's return at 1M steps.
CLASSIC = {"acrobot": -70.0, "cartpole": 500.0, "mountain_car": -108.0}


def paper_ad(game: str) -> float | None:
    if game in MINATAR:
        return MINATAR[game][0]
    return CLASSIC.get(game)
