"""PyTorch peer of `cargo bench -p confmerge-bench --bench speed` (train_epoch_3000x150): the
paper's network (fused torch.nn.LSTM) trained for one epoch on 3000 trajectories x 150 steps
with masked MSE and Adam, on the CPU with 2 threads. Prints the median seconds per epoch.

    python bench/peers/torch_train.py [--batch 256] [--epochs 3]
"""

import argparse
import statistics
import time

import torch

parser = argparse.ArgumentParser()
parser.add_argument("--batch", type=int, default=256)
parser.add_argument("--epochs", type=int, default=3)
args = parser.parse_args()
torch.set_num_threads(2)
torch.manual_seed(0)
N, T, L = 3000, 150, 10


class Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.enc = torch.nn.Sequential(torch.nn.Linear(8, 10), torch.nn.ReLU(), torch.nn.Linear(10, 6), torch.nn.ReLU())
        self.lstm = torch.nn.LSTM(6, 6)
        self.heads = torch.nn.ModuleList(
            [torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1), torch.nn.ReLU()) for _ in range(L)]
        )

    def forward(self, x):  # (T, B, 8)
        h, _ = self.lstm(self.enc(x))
        return torch.cat([head(h) for head in self.heads], dim=2)


x = torch.randn(T, N, 8)
y = torch.rand(T, N, L) * 2
mask = (torch.rand(T, N, L) < 0.6).float()
net = Net()
opt = torch.optim.Adam(net.parameters(), lr=5e-3)
times = []
for _ in range(args.epochs):
    start = time.perf_counter()
    for b in range(0, N, args.batch):
        sl = slice(b, b + args.batch)
        opt.zero_grad()
        out = net(x[:, sl])
        loss = ((out - y[:, sl]) ** 2 * mask[:, sl]).sum() / mask[:, sl].sum()
        loss.backward()
        opt.step()
    times.append(time.perf_counter() - start)
print(f"torch {torch.__version__}: batch {args.batch}: median {statistics.median(times):.3f} s/epoch over {args.epochs} epochs")
