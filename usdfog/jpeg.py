"""What a JPEG file's compression did to its pixels, as an error model the fit can carry.

A baseline JPEG stores each 8x8 block of its Y, Cb and Cr planes (chroma usually at half resolution
each way, 4:2:0) as DCT coefficients, each rounded to a multiple of its quantisation step q (the file's
DQT tables). The decoded pixels' error is therefore neither white nor independent between neighbours:
within a block it is a sum of the 64 DCT basis images, each with its own coefficient error, and
blocks are independent of one another. This module reads the tables from the file (`read_tables`)
and estimates every block's coefficient error variances from the decoded image (`BlockError`):

- a coefficient that decoded non-zero was rounded to its step: its error is uniform, q^2 / 12. It is
  not independent between blocks: where the image is smooth, neighbouring blocks hold nearly the same
  coefficient, and the same value rounds to the same error. Over the blocks whose same frequency
  decoded to the same non-zero index and that touch across or down (`shared_groups`), SHARED of
  that variance is one error they all share, the rest each block's own;
- one that decoded to zero was smaller than q / 2, and such coefficients cluster near zero: their
  error is the coefficient itself. Its variance is the Laplacian model's (DCT coefficients are
  close to Laplacian, Lam and Goodman 2000) truncated to |c| < q / 2, with the Laplacian's scale
  from the share of that frequency's coefficients that are non-zero in the blocks around
  (P(|c| > q/2) = exp(-q / 2b)); at most q^2 / 12.

`BlockError.covariance` turns those variances into the covariance of any linear combinations of the
image's pixels (the fit's filtered samples): chroma error reaches an image pixel through the
decoder's upsampling (libjpeg's "fancy" triangle filter for 2x). Display values are in [0, 1]; the
tables are in 8-bit units.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them

# Zig-zag order: ZIGZAG[k] is the natural (row-major) index of the k-th coefficient in the file.
ZIGZAG = np.array([0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27,
                   20, 13, 6, 7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58,
                   59, 52, 45, 38, 31, 39, 46, 53, 60, 61, 54, 47, 55, 62, 63])
# JPEG's YCbCr (ITU-T T.871): RGB = Y + CB * Cb + CR * Cr, the colour each plane's error takes.
CB = np.array([0.0, -0.344136, 1.772])
CR = np.array([1.402, -0.714136, 0.0])
NEIGHBOURHOOD = 5            # blocks each way over which a frequency's share of non-zero coefficients is counted
# The share of a non-zero coefficient's rounding error that the blocks of its group share (module
# docstring). Measured on benchmarks/references.py's targets (four families, quality 75 to 95: each
# decoded file's coefficients against the encoder's input): between blocks of the same non-zero
# index, the errors' correlation was 0.29-0.77 one block apart across and down (most near 0.5), and
# 0.03-0.59 three apart; between blocks of different indices within 0.25 of 0. With every block's
# error independent, a value that many blocks see had too small a sigma: a colour ratio converged at
# 3.5 of it, the ambient at 3.3 (issue 19).
SHARED = 0.5
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _dct_matrix() -> np.ndarray:
    """The orthonormal 8-point DCT-II (JPEG's transform: coefficients = D @ block @ D.T)."""
    k, x = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    d = np.cos((2 * x + 1) * k * np.pi / 16) * np.sqrt(2 / 8)
    d[0] /= np.sqrt(2)
    return d


DCT = _dct_matrix()
# BASIS[m, k]: the value at in-block pixel m (row-major) of coefficient k's basis image (row-major
# (v, u): vertical frequency v, horizontal u).
BASIS = np.einsum("vy,ux->yxvu", DCT, DCT).reshape(64, 64)


@dataclasses.dataclass(frozen=True)
class Tables:
    """A JPEG's quantisation steps (8x8, natural order, 8-bit units) and its chroma planes' size
    relative to the image (`chroma_step`: image pixels per chroma pixel, x and y); chroma None for a
    greyscale file."""

    luma: np.ndarray
    chroma: tuple[np.ndarray, np.ndarray] | None
    chroma_step: tuple[int, int] = (1, 1)


def read_tables(path: str | pathlib.Path) -> Tables | None:
    """The quantisation tables of a JPEG file and its sampling factors, from its DQT and SOF markers;
    None where the file does not hold them as baseline or progressive JPEG does (then the fit keeps
    its white-noise model)."""
    try:
        return _parse(pathlib.Path(path).read_bytes())
    except (IndexError, ValueError):     # a segment cut short: the decoder judged the pixels; no model
        return None


def _parse(data: bytes) -> Tables | None:
    if data[:2] != b"\xff\xd8":
        return None
    tables: dict[int, np.ndarray] = {}
    components = None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:              # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD9)):
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        segment = data[i + 4:i + 2 + length]
        if marker == 0xDB:
            j = 0
            while j < len(segment):
                precision, slot = segment[j] >> 4, segment[j] & 15
                size = 128 if precision else 64
                raw = np.frombuffer(segment[j + 1:j + 1 + size], dtype=">u2" if precision else np.uint8)
                if len(raw) != 64:
                    return None
                table = np.empty(64)
                table[ZIGZAG] = raw
                tables[slot] = table.reshape(8, 8)
                j += 1 + size
        elif marker in _SOF:
            count = segment[5]
            components = [(segment[6 + 3 * c + 1] >> 4, segment[6 + 3 * c + 1] & 15, segment[6 + 3 * c + 2])
                          for c in range(count)]
        elif marker == 0xDA:
            break
        i += 2 + length
    if not components or any(c[2] not in tables for c in components):
        return None
    luma = tables[components[0][2]]
    if len(components) < 3:
        return Tables(luma, None)
    h_max = max(c[0] for c in components)
    v_max = max(c[1] for c in components)
    cb, cr = components[1], components[2]
    if (cb[0], cb[1]) != (cr[0], cr[1]) or h_max % cb[0] or v_max % cb[1]:
        return None
    return Tables(luma, (tables[cb[2]], tables[cr[2]]), (h_max // cb[0], v_max // cb[1]))


SCALES = 2.0 ** np.linspace(-8, 4, 49)     # Laplacian scales tried, in units of the step q


def _truncated_variance(b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """E[c^2 | |c| < t] for a Laplacian of scale b (at most the uniform t^2 / 3)."""
    a = np.exp(-t / b)
    var = (2 * b ** 2 - a * (t ** 2 + 2 * b * t + 2 * b ** 2)) / np.maximum(1 - a, 1e-300)
    return np.clip(var, 0.0, t ** 2 / 3)


def _block_variances(plane: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per block (BY, BX) and coefficient (64, row-major (v, u)) the variance of the decoded
    coefficient's error, in 8-bit units squared, for a decoded plane (8-bit units, level-shifted),
    and the decoded index (coefficient / q) there.

    A zero coefficient's variance is the truncated Laplacian's whose scale b is the most likely
    given that frequency's coefficients in the NEIGHBOURHOOD x NEIGHBOURHOOD blocks around: Z of them
    zero (|c| < q/2) and N non-zero with magnitudes summing to S, log L(b) = Z log(1 - exp(-q/2b))
    - N log b - S / b (where every one is zero, the smallest scale tried: they are far below q)."""
    h, w = plane.shape
    padded = np.pad(plane, ((0, -h % 8), (0, -w % 8)), mode="edge")     # encoders pad by replication
    blocks = padded.reshape(padded.shape[0] // 8, 8, padded.shape[1] // 8, 8).transpose(0, 2, 1, 3)
    coefficients = np.einsum("vy,abyx,ux->abvu", DCT, blocks, DCT)
    index = np.round(coefficients / q)
    nonzero = index != 0
    n = NEIGHBOURHOOD

    def summed(a):
        return scipy.ndimage.uniform_filter(a.astype(np.float64), size=(n, n, 1, 1), mode="nearest") * n * n

    count, total = summed(nonzero), summed(np.abs(index) * q)
    zeros = n * n - count
    t = q / 2
    best, best_ll = np.zeros_like(count), np.full(count.shape, -np.inf)
    for scale in SCALES:
        b = scale * q
        ll = zeros * np.log(-np.expm1(-t / b)) - count * np.log(b) - total / b
        better = ll > best_ll
        best, best_ll = np.where(better, b, best), np.where(better, ll, best_ll)
    var = np.where(nonzero, q ** 2 / 12, _truncated_variance(best, t))
    return var.reshape(*var.shape[:2], 64), index.reshape(*index.shape[:2], 64)


def shared_groups(index: np.ndarray) -> np.ndarray:
    """For a plane's decoded indices (BY, BX, 64), every coefficient's group (same shape): the blocks
    that hold the same non-zero index at that frequency, connected through neighbours across or down
    that hold it too, are one group (numbered from 0); -1 where the coefficient decoded to zero."""
    node = np.arange(index.size).reshape(index.shape)
    rows, cols = [], []
    for a, b in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1, :], np.s_[1:, :])):
        same = (index[a] == index[b]) & (index[a] != 0)
        rows.append(node[a][same])
        cols.append(node[b][same])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    graph = scipy.sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(index.size, index.size))
    labels = scipy.sparse.csgraph.connected_components(graph, directed=False)[1].reshape(index.shape)
    nonzero = index != 0
    groups = np.full(index.shape, -1)
    groups[nonzero] = np.unique(labels[nonzero], return_inverse=True)[1]
    return groups


class BlockError:
    """The error a JPEG's compression left in its decoded pixels, per block and coefficient (module
    docstring), from the file's tables and its decoded RGB (H, W, 3) in [0, 1]: per plane (`luma`,
    and `chroma` Cb and Cr or None) its variances and decoded indices, each (BY, BX, 64)."""

    def __init__(self, tables: Tables, rgb: np.ndarray):
        self.tables = tables
        self.size = rgb.shape[1], rgb.shape[0]
        rgb8 = 255.0 * np.asarray(rgb, dtype=np.float64)
        y = rgb8 @ np.array([0.299, 0.587, 0.114]) - 128.0
        self.luma = _block_variances(y, tables.luma)
        self.chroma = None
        if tables.chroma is not None:
            sx, sy = tables.chroma_step
            cb = rgb8 @ np.array([-0.168736, -0.331264, 0.5])
            cr = rgb8 @ np.array([0.5, -0.418688, -0.081312])
            self.chroma = tuple(_block_variances(_downsample(c, sx, sy), q) for c, q in zip((cb, cr), tables.chroma))

    def covariance(self, pixels: np.ndarray, luma: scipy.sparse.spmatrix, chroma: scipy.sparse.spmatrix) -> list[tuple[np.ndarray, np.ndarray]]:
        """The compression error of N combinations of the image's `pixels` (P, 2: x, y), through
        `luma` (N, P) for the Y plane and `chroma` (N, P) for the chroma planes (patterns.Sampler's
        weights): per plane, its colour in RGB (3,) and the (N, N) covariance of its error in those
        combinations, display units squared."""
        out = [(np.ones(3), self._plane_covariance(luma @ self._projection(pixels, (1, 1)), self.luma))]
        if self.chroma is not None:
            projected = chroma @ self._projection(pixels, self.tables.chroma_step)
            out += [(colour, self._plane_covariance(projected, var)) for colour, var in zip((CB, CR), self.chroma)]
        return out

    def _projection(self, pixels: np.ndarray, step: tuple[int, int]) -> scipy.sparse.csr_matrix:
        """(P, blocks x 64): each image pixel's value as the plane's DCT coefficients (through the
        decoder's upsampling where the plane is subsampled), on the plane's blocks (row-major)."""
        sx, sy = step
        w, h = self.size
        cw, ch = -(-w // sx), -(-h // sy)
        bw = -(-cw // 8)
        x, y = pixels[:, 0].astype(np.int64), pixels[:, 1].astype(np.int64)
        rows, cols, vals = [], [], []
        for (cx, wx) in _upsampling(x, sx, cw):
            for (cy, wy) in _upsampling(y, sy, ch):
                block = (cy // 8) * bw + cx // 8
                m = (cy % 8) * 8 + cx % 8
                rows.append(np.repeat(np.arange(len(x)), 64))
                cols.append((block[:, None] * 64 + np.arange(64)).ravel())
                vals.append(((wx * wy)[:, None] * BASIS[m]).ravel())
        blocks = -(-ch // 8) * bw
        return scipy.sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                       shape=(len(x), blocks * 64))

    @staticmethod
    def _plane_covariance(projected: scipy.sparse.spmatrix, plane: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """P V P^T for the plane's coefficient errors V (display units squared): each coefficient's
        own part on the diagonal, and each shared group's one error (SHARED of its coefficients'
        variance) through the group's summed projection."""
        variances, index = plane
        groups = shared_groups(index).reshape(-1)
        var = variances.reshape(-1) / 255.0 ** 2
        grouped = np.flatnonzero(groups >= 0)
        own = var.copy()
        own[grouped] *= 1.0 - SHARED
        U = scipy.sparse.csr_matrix((np.sqrt(SHARED * var[grouped]), (grouped, groups[grouped])),
                                    shape=(len(var), int(groups.max(initial=-1)) + 1))
        PU = projected @ U
        return np.asarray((projected @ scipy.sparse.diags(own) @ projected.T + PU @ PU.T).todense())


def _downsample(plane: np.ndarray, sx: int, sy: int) -> np.ndarray:
    """A chroma plane at the file's resolution, from the decoded image's: the mean of each sx x sy cell."""
    if sx == sy == 1:
        return plane
    h, w = plane.shape
    padded = np.pad(plane, ((0, -h % sy), (0, -w % sx)), mode="edge")
    return padded.reshape(padded.shape[0] // sy, sy, padded.shape[1] // sx, sx).mean(axis=(1, 3))


def _upsampling(coord: np.ndarray, step: int, size: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The plane pixels an image coordinate's value is made of, with their weights: itself at full
    resolution; libjpeg's triangle filter at 2x (3/4 the nearest, 1/4 the next nearest); the
    nearest otherwise."""
    if step == 1:
        return [(coord, np.ones(len(coord)))]
    near = coord // step
    if step != 2:
        return [(near, np.ones(len(coord)))]
    other = np.clip(np.where(coord % 2 == 0, near - 1, near + 1), 0, size - 1)
    return [(near, np.full(len(coord), 0.75)), (other, np.full(len(coord), 0.25))]
