"""The paper's reported numbers (mean episode return after 10M paper timesteps, 5 seeds)."""

PAPER_RESULTS = {
    # task: {algo: return}
    "InvertedDoublePendulum-P": {"gail": 109, "gail-stack": 1351, "gail-rr": 8965, "gail-rf": 9103, "bmil": 9104,
                                 "bmil-encoding": 8883, "expert": 9300},
    "Hopper-P": {"gail": 157, "gail-stack": 517, "gail-rr": 955, "gail-rf": 2164, "bmil": 2665,
                 "bmil-encoding": 2700, "expert": 3200},
    "Ant-P": {"gail": 895, "gail-stack": 1056, "gail-rr": -533, "gail-rf": 1612, "bmil": 1832,
              "bmil-encoding": 1784, "expert": 2400},
    "Walker2d-P": {"gail": 357, "gail-stack": 562, "gail-rr": 400, "gail-rf": 3188, "bmil": 4038,
                   "bmil-encoding": 4043, "expert": 4500},
    "Humanoid-P": {"gail": 1686, "gail-stack": 1284, "gail-rr": 3829, "gail-rf": 2761, "bmil": 4382,
                   "bmil-encoding": 4322, "expert": 4800},
    "HalfCheetah-P": {"gail": 205, "gail-stack": -948, "gail-rr": -922, "gail-rf": 5011, "bmil": 5860,
                      "bmil-encoding": 5912, "expert": 6500},
    "InvertedDoublePendulum-V": {"gail-rf": 4988, "bmil": 6578},
    "Walker2d-V": {"gail-rf": 1539, "bmil": 4199},
}
PAPER_STD = {  # BMIL's +- over 5 seeds
    "InvertedDoublePendulum-P": 134, "Hopper-P": 70, "Ant-P": 92, "Walker2d-P": 259, "Humanoid-P": 117,
    "HalfCheetah-P": 171,
}


def paper_value(task: str, algo: str):
    return PAPER_RESULTS.get(task, {}).get(algo)
