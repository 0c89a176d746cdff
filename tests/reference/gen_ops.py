#!/usr/bin/python3
"""Golden data for the tensor layer: elementwise ops with broadcasting, reductions, matmul, joining
and indexing (forward values from torch in float64), torch autograd gradients at non-smooth points,
and the expected first outputs of forediff's RNG (xoshiro256** seeded by splitmix64), computed here
with plain Python integers from the published reference algorithms.

Output: argv[1]/ops.safetensors. Views used by the C++ tests (transposes, slices, expands) are
described next to each case; the stored arrays are always the contiguous base tensors.
"""
import math
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from golden import save_safetensors  # noqa: E402

M64 = (1 << 64) - 1
out = {}


def put(name, value):
    out[name] = value.detach().clone() if torch.is_tensor(value) else np.asarray(value)


# ---------------------------------------------------------------------------------------------
# RNG: splitmix64 (Vigna, https://prng.di.unimi.it/splitmix64.c) and xoshiro256** 1.0
# (Blackman & Vigna, https://prng.di.unimi.it/xoshiro256starstar.c), transcribed line by line.


class SplitMix64:
    def __init__(self, seed):
        self.x = seed & M64

    def next(self):
        self.x = (self.x + 0x9E3779B97F4A7C15) & M64
        z = self.x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
        return z ^ (z >> 31)


def rotl(x, k):
    return ((x << k) | (x >> (64 - k))) & M64


class Xoshiro256ss:
    def __init__(self, seed):
        sm = SplitMix64(seed)
        self.s = [sm.next() for _ in range(4)]
        self.spare = None

    def next(self):
        s = self.s
        result = (rotl((s[1] * 5) & M64, 7) * 9) & M64
        t = (s[1] << 17) & M64
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = rotl(s[3], 45)
        return result

    def uniform_double(self):  # 53 top bits, exact in binary64
        return (self.next() >> 11) * 2.0 ** -53

    def uniform_float(self):  # 24 top bits, exact in binary32
        return (self.next() >> 40) * 2.0 ** -24

    def randint(self, low, high):  # rejection sampling, as documented in core/rng.hpp
        rng = high - low
        limit = M64 - (M64 % rng)
        while True:
            x = self.next()
            if x < limit:
                return low + x % rng

    def normal(self):  # Box-Muller in double, cos value first, sin value kept for the next call
        if self.spare is not None:
            v, self.spare = self.spare, None
            return v
        u1 = 1.0 - self.uniform_double()
        u2 = self.uniform_double()
        r = math.sqrt(-2.0 * math.log(u1))
        a = 6.283185307179586476925 * u2
        self.spare = r * math.sin(a)
        return r * math.cos(a)


# splitmix64's published first output for seed 0 (used by every xoshiro seeding example).
assert SplitMix64(0).next() == 0xE220A8397B1DCDAF


def as_i64(values):
    return np.array(values, dtype=np.uint64).view(np.int64)


for seed in (0, 42, 123456789):
    g = Xoshiro256ss(seed)
    put(f"rng.s{seed}.state", as_i64(list(g.s)))
    put(f"rng.s{seed}.u64", as_i64([g.next() for _ in range(8)]))
g = Xoshiro256ss(42)
put("rng.s42.uniform_double", np.array([g.uniform_double() for _ in range(6)], dtype=np.float64))
g = Xoshiro256ss(42)
put("rng.s42.uniform_float", np.array([g.uniform_float() for _ in range(6)], dtype=np.float32))
g = Xoshiro256ss(42)
put("rng.s42.randint_m3_7", np.array([g.randint(-3, 7) for _ in range(32)], dtype=np.int64))
g = Xoshiro256ss(7)
put("rng.s7.normal", np.array([g.normal() for _ in range(7)], dtype=np.float64))

# ---------------------------------------------------------------------------------------------
# elementwise

torch.manual_seed(0)
D = torch.float64


def randn(*shape):
    return torch.randn(*shape, dtype=D)


def uniform(lo, hi, *shape):
    return lo + (hi - lo) * torch.rand(*shape, dtype=D)


# Broadcast [3,1,4] with [2,1] -> [3,2,4]; a is positive so pow is real.
a = uniform(0.5, 2.0, 3, 1, 4)
b = uniform(0.5, 2.0, 2, 1) * torch.tensor([[1.0], [-1.0]], dtype=D)
put("bin.a", a)
put("bin.b", b)
put("bin.add", a + b)
put("bin.sub", a - b)
put("bin.mul", a * b)
put("bin.div", a / b)
put("bin.pow", torch.pow(a, b))

# A 0-d operand on either side.
a = uniform(0.5, 2.0, 3, 4)
s = torch.tensor(1.7, dtype=D)
put("sc.a", a)
put("sc.s", s)
put("sc.add", a + s)
put("sc.sub_sa", s - a)
put("sc.mul", a * s)
put("sc.div_as", a / s)
put("sc.div_sa", s / a)
put("sc.pow_as", torch.pow(a, s))
put("sc.ss_mul", s * s)

# Non-contiguous operands: a = a_base.t(), b = b_base[:, ::2], c = c_base.expand(3, 4).
a_base = randn(4, 3)
b_base = randn(3, 8)
c_base = uniform(0.5, 1.5, 1, 4)
a, b, c = a_base.t(), b_base[:, ::2], c_base.expand(3, 4)
put("nc.a_base", a_base)
put("nc.b_base", b_base)
put("nc.c_base", c_base)
put("nc.add_ab", a + b)
put("nc.sub_ca", c - a)
put("nc.mul_ac", a * c)
put("nc.div_bc", b / c)
put("nc.exp_a", torch.exp(a))
put("nc.tanh_b", torch.tanh(b))
put("nc.neg_c", -c)

# Unary ops on x, with exact zeros, the softplus threshold (20) and beyond.
x = randn(5, 7) * 3
x[0, 0] = 0.0
x[0, 1] = 20.0
x[0, 2] = 25.0
x[0, 3] = -25.0
x[0, 4] = 19.5
x[0, 5] = -0.0
put("un.x", x)
unary = {
    "neg": torch.neg, "exp": torch.exp, "sin": torch.sin, "cos": torch.cos, "tanh": torch.tanh,
    "sigmoid": torch.sigmoid, "relu": torch.relu, "softplus": torch.nn.functional.softplus,
    "mish": torch.nn.functional.mish, "silu": torch.nn.functional.silu, "abs": torch.abs,
    "square": torch.square,
}
for name, f in unary.items():
    put(f"un.{name}", f(x))
    # Transposed and strided views: x.t() and x[:, 1::2].
    put(f"un_t.{name}", f(x.t()))
    put(f"un_s.{name}", f(x[:, 1::2]))
put("un.clamp", torch.clamp(x, -0.5, 0.7))
p = uniform(0.1, 5.0, 5, 7)
put("un.p", p)
put("un.log", torch.log(p))
put("un.sqrt", torch.sqrt(p))
put("un.rsqrt", torch.rsqrt(p))
put("un.pow2_5", torch.pow(p, 2.5))
put("un_t.log", torch.log(p.t()))

# where(cond [3,1,4], a [2,1], b [4]) -> [3,2,4]
cond = (torch.rand(3, 1, 4) > 0.5).to(D)
wa = randn(2, 1)
wb = randn(4)
put("where.cond", cond)
put("where.a", wa)
put("where.b", wb)
put("where.out", torch.where(cond != 0, wa, wb))

# ---------------------------------------------------------------------------------------------
# reductions over [3,4,5]; the permuted case reduces x.permute(2, 0, 1).

x = randn(3, 4, 5)
put("red.x", x)
dim_sets = {"all": [], "d0": [0], "d1": [1], "d2": [2], "dm1": [-1], "d0_2": [0, 2], "d1_2": [1, 2],
            "d012": [0, 1, 2]}


def reduce_all(prefix, t):
    for key, dims in dim_sets.items():
        for keep in (0, 1):
            dd = dims if dims else list(range(t.dim()))
            suffix = f"{key}.k{keep}"
            put(f"{prefix}.sum.{suffix}", torch.sum(t, dim=dd, keepdim=bool(keep)))
            put(f"{prefix}.mean.{suffix}", torch.mean(t, dim=dd, keepdim=bool(keep)))
            put(f"{prefix}.var1.{suffix}", torch.var(t, dim=dd, unbiased=True, keepdim=bool(keep)))
            put(f"{prefix}.var0.{suffix}", torch.var(t, dim=dd, unbiased=False, keepdim=bool(keep)))


reduce_all("red", x)
reduce_all("redp", x.permute(2, 0, 1))

# max/min with many ties (values from {0, 1, 2}); torch returns the first index of a tie.
xt = torch.randint(0, 3, (4, 6)).to(D)
put("mm.x", xt)
for dim in (0, 1):
    for keep in (0, 1):
        for name, f in (("max", torch.max), ("min", torch.min)):
            v, i = f(xt, dim=dim, keepdim=bool(keep))
            ref = (np.argmax if name == "max" else np.argmin)(xt.numpy(), axis=dim)
            assert np.array_equal(i.numpy().reshape(ref.shape), ref), "torch tie rule is not first-index"
            put(f"mm.{name}.d{dim}.k{keep}.values", v)
            put(f"mm.{name}.d{dim}.k{keep}.indices", i)
x3 = randn(3, 4, 5)
put("mm3.x", x3)
v, i = torch.max(x3.permute(1, 2, 0), dim=1)
put("mm3.max_perm.values", v)
put("mm3.max_perm.indices", i)

# ---------------------------------------------------------------------------------------------
# matmul


def mm_case(name, a, b, a_store=None, b_store=None):
    put(f"mat.{name}.a", a if a_store is None else a_store)
    put(f"mat.{name}.b", b if b_store is None else b_store)
    put(f"mat.{name}.out", torch.matmul(a, b))


mm_case("batch_2d", randn(2, 3, 4), randn(4, 5))
mm_case("bcast", randn(5, 1, 3, 4), randn(2, 4, 6))
at = randn(4, 3)
bt = randn(300, 4)
mm_case("trans_wide", at.t(), bt.t(), at, bt)  # stored bases, use a_base.t() and b_base.t()
mm_case("wide", randn(3, 4), randn(4, 300))
mm_case("vec_mat", randn(4), randn(4, 5))
mm_case("mat_vec", randn(3, 4), randn(4))
mm_case("vec_vec", randn(4), randn(4))
mm_case("bmat_vec", randn(2, 3, 4), randn(4))
mm_case("vec_bmat", randn(4), randn(2, 4, 5))
bb = randn(2, 5, 4)
mm_case("batch_trans", randn(2, 3, 4), bb.transpose(1, 2), None, bb)  # b = b_base.transpose(1, 2)
asl = randn(3, 8)
mm_case("sliced", asl[:, 2:6], randn(4, 5), asl)  # a = a_base.narrow(1, 2, 4)

# ---------------------------------------------------------------------------------------------
# concat, stack, index_select, gather

p0, p1, p2, p3b = randn(2, 3), randn(2, 5), randn(4, 3), randn(3, 2)
put("cat.p0", p0)
put("cat.p1", p1)
put("cat.p2", p2)
put("cat.p3_base", p3b)
put("cat.d1", torch.cat([p0, p1], dim=1))
put("cat.d0", torch.cat([p0, p2, p0], dim=0))
put("cat.nc", torch.cat([p0, p3b.t()], dim=0))  # p3 = p3_base.t()
s0, s1, s2 = randn(2, 3), randn(2, 3), randn(2, 3)
put("stack.s0", s0)
put("stack.s1", s1)
put("stack.s2", s2)
for d in (0, 1, 2):
    put(f"stack.d{d}", torch.stack([s0, s1, s2], dim=d))

xi = randn(4, 5)
put("isel.x", xi)
i0 = torch.tensor([3, 0, 3], dtype=torch.int64)
i1 = torch.tensor([4, 1, 1, 0], dtype=torch.int64)
put("isel.i0", i0)
put("isel.i1", i1)
put("isel.d0", torch.index_select(xi, 0, i0))
put("isel.d1", torch.index_select(xi, 1, i1))
put("isel.d1_t", torch.index_select(xi.t(), 1, i0))  # on x.t()

xg = randn(3, 4)
put("gather.x", xg)
g1 = torch.randint(0, 4, (3, 2))
g0 = torch.randint(0, 3, (2, 4))
put("gather.i1", g1)
put("gather.i0", g0)
put("gather.d1", torch.gather(xg, 1, g1))
put("gather.d0", torch.gather(xg, 0, g0))
x3 = randn(2, 3, 4)
g3 = torch.randint(0, 3, (2, 5, 3))
put("gather3.x", x3)
put("gather3.i", g3)
put("gather3.d1", torch.gather(x3, 1, g3))

# ---------------------------------------------------------------------------------------------
# autograd at non-smooth points, and one composite graph


def grad_of(f, x):
    x = x.clone().requires_grad_(True)
    y = f(x)
    y.backward(torch.ones_like(y))
    return x.grad


xn = torch.tensor([-1.0, 0.0, 2.0, -0.0, 1e-300], dtype=D)
put("ag.x", xn)
put("ag.relu", grad_of(torch.relu, xn))
put("ag.abs", grad_of(torch.abs, xn))
xc = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0, 0.25], dtype=D)
put("ag.clamp_x", xc)
put("ag.clamp", grad_of(lambda t: torch.clamp(t, -0.5, 0.5), xc))
xs = torch.tensor([19.0, 20.0, 21.0, -30.0], dtype=D)
put("ag.softplus_x", xs)
put("ag.softplus", grad_of(torch.nn.functional.softplus, xs))
put("ag.mish", grad_of(torch.nn.functional.mish, xs))
xm = torch.tensor([[1.0, 3.0, 3.0, 0.0], [2.0, 2.0, 1.0, 2.0], [5.0, 4.0, 5.0, 5.0]], dtype=D)
put("ag.max_x", xm)
put("ag.max_d1", grad_of(lambda t: torch.max(t, dim=1).values, xm))
put("ag.max_d0", grad_of(lambda t: torch.max(t, dim=0).values, xm))
put("ag.min_d1", grad_of(lambda t: torch.min(t, dim=1).values, xm))

# loss = sum(mish(A @ B + c) * w) + var(A, dim 1).sum(), gradients for A, B, c.
A, B, cb, w = randn(2, 3, 4), randn(4, 5), randn(5), randn(2, 3, 5)
put("comp.A", A)
put("comp.B", B)
put("comp.c", cb)
put("comp.w", w)
Ar, Br, cr = (t.clone().requires_grad_(True) for t in (A, B, cb))
loss = (torch.nn.functional.mish(Ar @ Br + cr) * w).sum() + torch.var(Ar, dim=1).sum()
loss.backward()
put("comp.loss", loss)
put("comp.gA", Ar.grad)
put("comp.gB", Br.grad)
put("comp.gc", cr.grad)

# golden.save_safetensors stores 0-d arrays as shape [1] (np.ascontiguousarray is at least 1-d), so
# the names of the 0-d results are listed in the metadata and the C++ side restores shape [].
scalars = sorted(k for k, v in out.items() if np.ndim(v.numpy() if torch.is_tensor(v) else v) == 0)
os.makedirs(sys.argv[1], exist_ok=True)
save_safetensors(os.path.join(sys.argv[1], "ops.safetensors"), out,
                 metadata={"generator": "gen_ops.py", "torch": torch.__version__, "zero_dim": ",".join(scalars)})
print(f"ops.safetensors: {len(out)} arrays")
