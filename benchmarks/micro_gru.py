"""Micro-benchmark behind docs/speed.md: a 5-step, 32-row, 256-unit GRU forward+backward as GRUCell
steps, as a hand-written GRU with the input projection batched over time, and as fused nn.GRU.

    python benchmarks/micro_gru.py [threads]
"""
import torch, time, sys
torch.set_num_threads(int(sys.argv[1]) if len(sys.argv)>1 else 1)
T,B,I,H=5,32,128,256
cell=torch.nn.GRUCell(I,H)
x=torch.randn(T,B,I,requires_grad=True); keep=torch.ones(T,B,1)
def cellwise():
    h=torch.zeros(B,H); out=[]
    for t in range(T):
        h=cell(x[t],h*keep[t]); out.append(h)
    return torch.stack(out)
def custom():
    gi=torch.nn.functional.linear(x,cell.weight_ih,cell.bias_ih)
    h=torch.zeros(B,H); out=[]
    for t in range(T):
        h=h*keep[t]
        gh=torch.nn.functional.linear(h,cell.weight_hh,cell.bias_hh)
        ir,iz,inn=gi[t].chunk(3,-1); hr,hz,hn=gh.chunk(3,-1)
        r=torch.sigmoid(ir+hr); z=torch.sigmoid(iz+hz); n=torch.tanh(inn+r*hn)
        h=n+z*(h-n); out.append(h)
    return torch.stack(out)
gru=torch.nn.GRU(I,H)
gru.weight_ih_l0=cell.weight_ih; gru.weight_hh_l0=cell.weight_hh; gru.bias_ih_l0=cell.bias_ih; gru.bias_hh_l0=cell.bias_hh
def fused():
    return gru(x)[0]
print("max diff custom", (cellwise()-custom()).abs().max().item(), "fused", (cellwise()-fused()).abs().max().item())
for name,f in [("cell",cellwise),("custom",custom),("fused",fused)]:
    for _ in range(20): f().sum().backward()
    t0=time.perf_counter(); n=300
    for _ in range(n): f().sum().backward()
    dt=(time.perf_counter()-t0)/n*1000
    t0=time.perf_counter()
    with torch.no_grad():
        for _ in range(n): f()
    df=(time.perf_counter()-t0)/n*1000
    print(f"{name}: fwd+bwd {dt:.3f} ms, fwd only {df:.3f} ms")
