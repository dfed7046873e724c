"""Your own torch model on mftraj's cached features, scored the way `mftraj evaluate` scores MFTraj.

    mftraj synth ngsim raw --recordings 1 --duration-s 60
    mftraj preprocess ngsim raw out
    python docs/examples/own_model.py out
"""

import sys

import mftraj
import torch

folder = mftraj.Folder(sys.argv[1])
H, F = folder.history_steps, folder.future_steps
torch.manual_seed(0)
# the target's own history (positions and mask, local frame, m) -> its future; a user's model reads any batch key
model = torch.nn.Sequential(torch.nn.Linear(3 * H, 128), torch.nn.ReLU(), torch.nn.Linear(128, 2 * F))


def forward(b: dict) -> torch.Tensor:  # [B, F, 2]
    x = torch.cat([b["hist"][:, 0].flatten(1), b["mask"][:, 0].float()], 1)
    return model(x).view(-1, F, 2)


opt = torch.optim.Adam(model.parameters(), lr=1e-3)
batches = folder.batches("train", 32, shuffle=True, seed=0)  # or DataLoader(batches, batch_size=None, num_workers=2)
for epoch in range(30):
    batches.set_epoch(epoch)
    for b in batches:  # `fut` and `fut_mask` serve the loss only: no model input
        err = (forward(b) - b["fut"]).norm(dim=-1)
        loss = (err * b["fut_mask"]).sum() / b["fut_mask"].sum().clamp(min=1)
        opt.zero_grad()
        loss.backward()
        opt.step()


# beside constant velocity and both linear fits, with the paired interval against the linear fit,
# on the split `mftraj evaluate` scores: the predictor sees the batch without `fut`/`fut_mask`
print(folder.score({"own": lambda b: forward(b)[:, None]}).table())
