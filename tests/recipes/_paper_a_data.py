"""Synthetic demo datasets shaped like the skills pipeline's robosuite demos (9-d proprio, object state padded
to 23, 7-d actions), with the pipeline's task names, so recipes run in seconds without collecting."""
from torchrl_skills.data import DemoWriter
from torchrl_skills.testing.data import make_episode

TASKS = ("Stack", "PickPlaceCan", "PickPlaceMilk", "Lift")


def write_demos(root, per_task=2, tasks=TASKS, lengths=(9, 13, 11, 7)):
    with DemoWriter(root, metadata={"env": "synthetic"}) as writer:
        i = 0
        for task in tasks:
            for _ in range(per_task):
                writer.add_episode(make_episode(lengths[i % len(lengths)], seed=i, image_keys=(), object_dim=23),
                                   task=task, language=f"do {task}")
                i += 1
    return root
