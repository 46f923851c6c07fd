"""The OrthoSkill lifecycle on a plain torch model, no LeRobot: three regression 'skills' in turn.

    python examples/continual_core.py

Prints, after each skill, the error on every skill learned so far, and the subspace occupancy per role.
"""

import torch
from torch import nn

from lerobot_orthoskill import OrthoSkillAdapter, RoleMap


class TinyVLA(nn.Module):
    def __init__(self, d=32, d_action=4):
        super().__init__()
        self.vlm = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))
        self.head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d), nn.GELU())
        self.decoder = nn.Linear(d, d_action)

    def forward(self, x):
        return self.decoder(self.head(self.vlm(x)))


def skill_data(seed, d=32, n_batches=8):
    g = torch.Generator().manual_seed(seed)
    mean = 2 * torch.randn(d, generator=g)
    target = torch.randn(d, 4, generator=g) / d**0.5
    batches = []
    for _ in range(n_batches):
        x = mean + torch.randn(16, d, generator=g)
        batches.append((x, torch.tanh(x @ target)))
    return batches


def main():
    torch.manual_seed(0)
    model = TinyVLA()
    roles = RoleMap(vlm=("vlm",), action_head=("head",), decoder="decoder")
    adapter = OrthoSkillAdapter.from_role_map(model, roles, min_dim=32, rank=8)

    def loss_fn(batch):
        x, y = batch
        return (model(x) - y).square().mean()

    skills = {name: skill_data(seed) for seed, name in enumerate(["a", "b", "c"])}
    for name, data in skills.items():
        adapter.begin_skill(name, adapter.learn_skill_gradients("pre", data, loss_fn, progress=False))
        opt = torch.optim.Adam(adapter.trainable_parameters().values(), lr=1e-2)
        for step in range(300):
            loss = loss_fn(data[step % len(data)])
            opt.zero_grad()
            loss.backward()
            opt.step()
        adapter.merge_adapters()
        record = adapter.end_skill(adapter.learn_skill_gradients("post", data, loss_fn, progress=False))
        with torch.no_grad():
            errors = {
                k: sum(loss_fn(b).item() for b in skills[k]) / len(skills[k]) for k in list(skills)[: record.index + 1]
            }
        print(
            f"after {name}: errors { ({k: round(v, 4) for k, v in errors.items()}) }, "
            f"m_k {record.added_dims_by_role}, SOR { ({k: round(v, 3) for k, v in record.sor_by_role.items()}) }"
        )


if __name__ == "__main__":
    main()
