"""Unit-variance sample offsets for the sample-based operators.

Every sampler returns offsets ``z`` of shape ``(n, k, m)`` (dimensionless, unit
variance per coordinate); the caller places sample ``j`` of query ``i`` at
``q_i + sigma * z[i, j]``.

Reproducibility and chunk independence
--------------------------------------
The offsets of query ``i`` depend only on ``(sampler, seed, k, m, i)``, never on how the
queries are split into chunks.  Queries are grouped into fixed *seed blocks* of
``block_queries(k) = max(1, 2**18 // k)`` consecutive indices; block ``b`` draws all
its offsets from its own generator seeded with ``mix_seed(seed, b)``.  A request for
queries ``[start, stop)`` generates the (at most a few) covering blocks in full and
slices them, so a chunked run reproduces an unchunked one bit for bit.

Samplers
--------
``iid``
    Independent standard normal offsets (``torch.randn`` with a block generator on the
    points' device).  The same seed on CPU and CUDA gives different, equally valid,
    samples.
``sobol``
    Scrambled Sobol points mapped through the inverse normal CDF.  Each seed block is
    one scrambled Sobol sequence (``torch.quasirandom.SobolEngine(scramble=True)``)
    of ``block_queries * k`` points, handed out in consecutive runs of ``k`` per
    query.  When ``k`` is a power of two every run of ``k`` starting at a multiple of
    ``k`` is a digital net, i.e. a well stratified set; other ``k`` still work but
    lose part of that balance.  Drawn on the CPU (SobolEngine is CPU only), identical on
    every device.
``shared``
    One stencil of ``k`` scrambled-Sobol normal offsets, generated once from the seed,
    shared by every query.  The least-squares operator is then one fixed matrix.
``antithetic`` / ``sobol-antithetic``
    ``k / 2`` offsets (iid, or a scrambled Sobol run of ``k / 2``) followed by their
    negatives (``k`` even).  The design is exactly symmetric: in a linear fit the field's
    even (curvature) part cannot leak into the gradient, and in a quadratic fit its odd
    part cannot leak into the Hessian, which i.i.d. and Sobol samples only achieve on
    average.
``spherical``
    One fixed antipodal design (``k / 2`` Fibonacci-lattice directions and their
    negatives, radii at stratified quantiles of the chi distribution, rescaled to unit
    variance) turned by an independent uniformly random rotation per query.
"""

from __future__ import annotations

import operator

import torch

from hnf_cli.errors import HnfUsageError

SAMPLERS: tuple[str, ...] = ("iid", "sobol", "shared", "antithetic", "sobol-antithetic", "spherical")
"""Names accepted by :func:`make_sampler` (and every ``sampler=`` option)."""
SYMMETRIC_SAMPLERS: tuple[str, ...] = ("antithetic", "sobol-antithetic", "spherical")
"""Samplers whose ``k`` offsets are ``k / 2`` pairs ``(z, -z)`` (``k`` must be even)."""

SAMPLES_PER_BLOCK: int = 2**18
"""Target number of samples (queries x k) in one seed block."""

_MASK64 = (1 << 64) - 1
_SOBOL_HALF_CELL = 2.0**-31  # SobolEngine returns multiples of 2**-30


def check_sampler(name: str) -> str:
    """Return ``name`` if it is a known sampler, else raise :class:`HnfUsageError`."""
    if name not in SAMPLERS:
        raise HnfUsageError(f"unknown sampler {name!r}; choose one of: {', '.join(SAMPLERS)}")
    return name


def resolve_seed(seed: int | None = None, generator: torch.Generator | None = None) -> int:
    """Turn the ``seed`` / ``generator`` options into one integer base seed.

    Parameters
    ----------
    seed
        Explicit base seed (any Python int; reduced modulo 2**63).
    generator
        A torch generator; one 63-bit integer is drawn from it.
    Neither given: one integer is drawn from torch's global generator, so
    ``torch.manual_seed`` makes unseeded runs reproducible too.
    """
    if seed is not None and generator is not None:
        raise HnfUsageError("give either seed or generator, not both")
    if seed is not None:
        try:
            if isinstance(seed, bool):
                raise TypeError
            value = operator.index(seed)  # int, numpy integers, ...
        except TypeError:
            raise HnfUsageError(f"seed must be an integer, got {seed!r}") from None
        return value % (1 << 63)
    device = generator.device if generator is not None else "cpu"
    return int(torch.randint(0, 2**62, (), generator=generator, device=device).item())


def mix_seed(seed: int, block: int) -> int:
    """Deterministic 63-bit seed for seed block ``block`` (splitmix64 finaliser)."""
    x = seed * 0x9E3779B97F4A7C15 + block * 0xBF58476D1CE4E5B9 + 0x94D049BB133111EB
    x &= _MASK64
    x ^= x >> 30
    x = (x * 0xBF58476D1CE4E5B9) & _MASK64
    x ^= x >> 27
    x = (x * 0x94D049BB133111EB) & _MASK64
    x ^= x >> 31
    return x >> 1


def block_queries(k: int) -> int:
    """Number of consecutive queries that share one seed block for ``k`` samples."""
    return max(1, SAMPLES_PER_BLOCK // k)


def sobol_normal(n: int, m: int, *, seed: int) -> torch.Tensor:
    """``n`` scrambled Sobol points in ``m`` dimensions through the normal inverse CDF.

    Returns
    -------
    torch.Tensor
        ``(n, m)`` float64 on the CPU.  Each uniform coordinate is moved to the
        centre of its ``2**-30`` cell, so it never reaches 0 or 1.
    """
    engine = torch.quasirandom.SobolEngine(m, scramble=True, seed=seed)
    u = engine.draw(n, dtype=torch.float64) + _SOBOL_HALF_CELL
    u = u.clamp_(_SOBOL_HALF_CELL, 1.0 - _SOBOL_HALF_CELL)
    return torch.special.ndtri(u)


def spherical_design(k: int, m: int) -> torch.Tensor:
    """The ``(k, m)`` float64 antipodal design of the ``spherical`` sampler (``k`` even).

    ``k / 2`` directions (a Fibonacci lattice on the circle or sphere; normalised Sobol
    points in other dimensions), each with a radius at a stratified quantile of the chi
    distribution with ``m`` degrees of freedom (in a golden-ratio order, so that radius and
    direction are unrelated), then their negatives; radii rescaled so that the mean squared
    coordinate is exactly 1.
    """
    import math

    from scipy.stats import chi2

    half = k // 2
    i = torch.arange(half, dtype=torch.float64)
    if m == 2:
        angle = 2 * math.pi * (i + 0.5) / half / 2  # half circle: the negatives fill the rest
        directions = torch.stack([torch.cos(angle), torch.sin(angle)], 1)
    elif m == 3:
        z = 1 - (2 * i + 1) / half  # Fibonacci lattice on the sphere
        phi = i * math.pi * (3 - math.sqrt(5))
        rho = torch.sqrt(1 - z * z)
        directions = torch.stack([rho * torch.cos(phi), rho * torch.sin(phi), z], 1)
    else:
        directions = sobol_normal(half, m, seed=0)
        directions = directions / directions.norm(dim=1, keepdim=True)
    order = torch.argsort(torch.frac(i * (math.sqrt(5) - 1) / 2))
    radii = torch.sqrt(torch.as_tensor(chi2.ppf(((order + 0.5) / half).numpy(), df=m), dtype=torch.float64))
    radii = radii * math.sqrt(m / float((radii**2).mean()))
    half_design = directions * radii.unsqueeze(1)
    return torch.cat([half_design, -half_design], 0)


def random_rotations(n: int, m: int, generator: torch.Generator, device: torch.device) -> torch.Tensor:
    """``(n, m, m)`` float64 rotations, uniform (Haar) over SO(m): QR of Gaussian matrices with
    the signs fixed, a reflection turned into a rotation."""
    a = torch.randn((n, m, m), generator=generator, dtype=torch.float64, device=device)
    q, r = torch.linalg.qr(a)
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    flip = torch.linalg.det(q) < 0
    q[flip, :, 0] = -q[flip, :, 0]
    return q


def shared_stencil(k: int, m: int, *, seed: int) -> torch.Tensor:
    """The ``(k, m)`` float64 CPU stencil used by the ``shared`` sampler for ``seed``."""
    return sobol_normal(k, m, seed=mix_seed(seed, -1))


class OffsetSampler:
    """Callable returning the offsets of a range of queries.

    ``sampler(start, stop)`` gives the ``(stop - start, k, m)`` float64 offsets of
    queries ``start .. stop - 1`` on ``device``; the result depends only on the
    query indices (see the module docstring).  The last generated seed block is
    cached, so consecutive chunks cost one block generation each.

    Parameters
    ----------
    name
        One of :data:`SAMPLERS`.
    k
        Samples per query.
    m
        Spatial dimension.
    seed
        Integer base seed (see :func:`resolve_seed`).
    device
        Device of the returned offsets.
    first_index
        Global index of local query 0: ``sampler(start, stop)`` returns the offsets of
        global queries ``first_index + start .. first_index + stop - 1`` (a shard or a
        streamed block of a larger query set draws what the whole run would).
    """

    def __init__(self, name: str, k: int, m: int, *, seed: int, device: torch.device | str,
                 first_index: int = 0) -> None:
        self.name = check_sampler(name)
        if k < 1:
            raise HnfUsageError(f"the number of samples k must be >= 1, got {k}")
        if self.name in SYMMETRIC_SAMPLERS and k % 2:
            raise HnfUsageError(f"the {self.name} sampler draws pairs (z, -z): k must be even, got {k}")
        self.k, self.m, self.seed = int(k), int(m), int(seed)
        self.device = torch.device(device)
        self.block = block_queries(self.k)
        if int(first_index) < 0:
            raise HnfUsageError(f"first_index must be >= 0, got {first_index}")
        self.first_index = int(first_index)
        self._cache: tuple[int, torch.Tensor] | None = None
        self._stencil: torch.Tensor | None = None

    @property
    def stencil(self) -> torch.Tensor:
        """The shared ``(k, m)`` stencil on ``device`` (``shared`` sampler only)."""
        if self.name != "shared":
            raise HnfUsageError(f"sampler {self.name!r} has no shared stencil")
        if self._stencil is None:
            self._stencil = shared_stencil(self.k, self.m, seed=self.seed).to(self.device)
        return self._stencil

    def _block(self, b: int) -> torch.Tensor:
        if self._cache is not None and self._cache[0] == b:
            return self._cache[1]
        s = mix_seed(self.seed, b)
        half = self.k // 2
        if self.name in ("iid", "antithetic"):
            gen = torch.Generator(device=self.device).manual_seed(s)
            k = self.k if self.name == "iid" else half
            z = torch.randn((self.block, k, self.m), generator=gen, dtype=torch.float64, device=self.device)
        elif self.name in ("sobol", "sobol-antithetic"):
            k = self.k if self.name == "sobol" else half
            z = sobol_normal(self.block * k, self.m, seed=s).reshape(self.block, k, self.m).to(self.device)
        else:  # spherical: the fixed design turned per query
            gen = torch.Generator(device=self.device).manual_seed(s)
            rotations = random_rotations(self.block, self.m, gen, self.device)
            design = spherical_design(self.k, self.m).to(self.device)
            z = torch.einsum("km,nlm->nkl", design, rotations)
        if self.name in ("antithetic", "sobol-antithetic"):
            z = torch.cat([z, -z], dim=1)
        self._cache = (b, z)
        return z

    def __call__(self, start: int, stop: int) -> torch.Tensor:
        n = stop - start
        if n < 0:
            raise ValueError("stop must be >= start")
        if self.name == "shared":
            return self.stencil.unsqueeze(0).expand(n, self.k, self.m)
        if n == 0:
            return torch.empty((0, self.k, self.m), dtype=torch.float64, device=self.device)
        start, stop = start + self.first_index, stop + self.first_index
        first, last = start // self.block, (stop - 1) // self.block
        parts = []
        for b in range(first, last + 1):
            z = self._block(b)
            lo = max(start - b * self.block, 0)
            hi = min(stop - b * self.block, self.block)
            parts.append(z[lo:hi])
        return parts[0] if len(parts) == 1 else torch.cat(parts, 0)


def make_sampler(
    name: str,
    k: int,
    m: int,
    *,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    first_index: int = 0,
) -> OffsetSampler:
    """Build an :class:`OffsetSampler`; ``seed``/``generator`` as in :func:`resolve_seed`,
    ``first_index`` as in :class:`OffsetSampler`.

    Examples
    --------
    >>> from hnf_cli.operators import make_sampler
    >>> sampler = make_sampler("sobol", 8, 3, seed=0)   # k = 8 offsets in 3D per query
    >>> z = sampler(0, 2)                               # those of queries 0 and 1
    >>> z.shape, z.dtype
    (torch.Size([2, 8, 3]), torch.float64)
    """
    check_sampler(name)
    return OffsetSampler(name, k, m, seed=resolve_seed(seed, generator), device=device, first_index=first_index)


def offsets(
    name: str,
    n: int,
    k: int,
    m: int,
    *,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Offsets of queries ``0 .. n-1``: ``(n, k, m)`` float64, unit variance."""
    return make_sampler(name, k, m, seed=seed, generator=generator, device=device)(0, n)


def iid(
    n: int,
    k: int,
    m: int,
    *,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """I.i.d. standard normal offsets, ``(n, k, m)`` float64."""
    return offsets("iid", n, k, m, seed=seed, generator=generator, device=device)


def sobol(
    n: int,
    k: int,
    m: int,
    *,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Scrambled-Sobol normal offsets in runs of ``k`` per query, ``(n, k, m)`` float64."""
    return offsets("sobol", n, k, m, seed=seed, generator=generator, device=device)


def shared(
    n: int,
    k: int,
    m: int,
    *,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """One scrambled-Sobol normal stencil repeated for all queries, ``(n, k, m)`` (a view)."""
    return offsets("shared", n, k, m, seed=seed, generator=generator, device=device)
