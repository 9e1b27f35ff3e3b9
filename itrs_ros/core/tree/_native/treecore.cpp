// Compiled search core for itrs_ros.tree: the same dynamic program as
// itrs_ros/tree_search.py (read its docstring for the units and the statistic),
// organised around pairwise statistics so that depth <= 4 subproblems never
// re-scan their samples more than once per feature pair.
//
// Objective (paper, "Training with Sparse Dataset"; OSDT's regularised risk):
// a leaf l costs n_l - n_l * max_a mean_l(a) + pen (reward criterion) or
// (#labelled - max_a #label a) + pen (misclassification), in sample units.
// best(S, d) = min(leaf(S), min_f best(S & f=0, d-1) + best(S & f=1, d-1)), a split
// with an empty child being illegal. The leaf option is kept at every node because
// a split can lower the value with missing rewards.
//
// Per-sample statistic w_i (input layout, N x (2n + 2)): [r_a * obs_a]_a, [obs_a]_a,
// 1, slack_i, where slack_i = 1 - b_i is the per-sample error bound of
// tree_search.per_sample_value_bound (valid with missing rewards, see there): any tree on
// a set S costs >= slack(S) + pen, and any split of S >= slack(S) + 2 * pen. The
// core keeps a compact copy (see Ctx::MOFF) padded to KP doubles.
//
// Kernels by remaining depth d of a node S:
//   d = 2: pair matrix P[h][k] = sum_{i in S} x_ih x_ik w_i (upper triangle, the
//          diagonal is the x_h = 1 child), all four grandchildren of (h, k) by
//          inclusion-exclusion, best depth-1 subtree on each side of every root h.
//   d = 3: P(S) and, per feature g, the pair matrix of the smaller child computed
//          directly and the sibling's by subtraction; depth-2 solve on both.
//   d = 4: P(S), P(S & f=1) for every f, then per feature pair (f, g) only the
//          smallest of the four quadrants is scanned, the others follow by
//          inclusion-exclusion; depth-2 solve on each quadrant gives every
//          depth-3 child and then the root.
//   d >= 5: recursion over root features with a cache keyed by the path literals
//          (the literal set determines the sample set).
// A deadline turns every kernel into an anytime search: the best complete tree so
// far is returned with a lower bound min(leaf, solved splits, slack + 2 pen for
// unsolved ones).

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <map>
#include <vector>

namespace {

constexpr double INF = std::numeric_limits<double>::infinity();
using Clock = std::chrono::steady_clock;

struct Struct {  // a tree in preorder: feature index, or -1 for a leaf
  std::vector<int32_t> code{-1};
};

struct Result {
  double cost = INF;
  double lb = -INF;
  bool complete = true;
  Struct tree;
};

struct D2 {  // a depth-<=2 tree: root h (or -1 = leaf), left/right split feature (-1 = leaf)
  double cost = INF;
  int h = -1, kl = -1, kr = -1;
};

struct Ctx {
  int N = 0, m = 0, n = 0, K = 0, KP = 0, mode = 0;
  // Layout of a statistic vector: w_a (n entries), then the observed counts m_a
  // (n entries, omitted when every reward is observed: m_a = count then, and for
  // misclassification, which does not use them), the count, and the slack (only when
  // pen > 0, the one case where the quadrant-level bound can prune). Smaller vectors
  // mean less work in the pair accumulation, which dominates.
  int MOFF = -1;           // first observed-count entry, -1 when omitted
  int CNT = 0, SLK = -1;   // count entry; slack entry or -1
  std::vector<double> slk; // per-row slack (1 - b_i), for bounds of row sets
  int mrow(int a) const { return MOFF < 0 ? CNT : MOFF + a; }
  double pen = 0.0;
  const uint8_t* X = nullptr;     // N x m
  std::vector<double> W;          // N x KP
  std::vector<std::vector<uint16_t>> ones;  // features equal to 1, per row
  bool has_deadline = false;
  Clock::time_point deadline;
  bool timed_out = false;
  int m_pad = 0;
  int ms = 0;  // stride of the depth-2 solver's SoA scratch
  std::vector<double> Xd;  // N x m_pad, X as 0.0/1.0 for the blocked product (may be empty)
  // Scratch for accumulate (bucketing rows by feature).
  mutable std::vector<int32_t> bucket_start, bucket_items, bucket_fill;
  // Scratch for the depth-2 solver (SoA over k).
  std::vector<double> s11, diag, c1, c2, c3, c4, side, qbw, qbm, tmp;
  std::vector<int> side_k, usable;
  std::vector<double> dg;  // m x KP diagonal scratch of the depth-2 solver

  bool expired() {
    if (timed_out) return true;
    if (has_deadline && Clock::now() > deadline) timed_out = true;
    return timed_out;
  }
};

inline double leaf_cost(const Ctx& c, const double* s) {
  const int n = c.n;
  const double cnt = s[c.CNT];
  if (c.mode == 1) {
    double sum = 0.0, mx = 0.0;
    for (int a = 0; a < n; ++a) { sum += s[a]; mx = std::max(mx, s[a]); }
    return sum - mx + c.pen;
  }
  double best = -1.0;
  for (int a = 0; a < n; ++a) {
    const double mm = s[c.mrow(a)];
    if (mm > 0.5) best = std::max(best, s[a] / mm);
  }
  return cnt - (best < 0.0 ? 0.0 : cnt * best) + c.pen;
}

// Sum of the per-sample error bounds 1 - b_i over a row set (any tree on it costs at
// least this plus pen, any split this plus 2 pen).
double slack_sum(const Ctx& c, const std::vector<int32_t>& rows) {
  double s = 0.0;
  for (int32_t i : rows) s += c.slk[i];
  return s;
}

// ------------------------------------------------------------ accumulation

// Rows are bucketed by feature h first, so that all updates of row h of P (m x KP
// doubles, a few KB) happen together and stay in L1; a row i with x_ih = 1 adds
// w_i to P[h][k] for every later feature k of its (sorted) ones list.
// 4 and 8 doubles; aligned(8) so that loads and stores may be unaligned.
typedef double v4d __attribute__((vector_size(32), aligned(8)));
typedef double v8d __attribute__((vector_size(64), aligned(8)));
template <int KP> struct Lane { typedef v4d type; static constexpr int width = 4; };
template <> struct Lane<8> { typedef v8d type; static constexpr int width = 8; };
template <> struct Lane<16> { typedef v8d type; static constexpr int width = 8; };

// Counting sort of the rows' ones by feature h: bucket_start[h] .. bucket_start[h+1]
// is feature h's range, bucket_fill its insertion cursors; returns the number of ones.
static size_t bucket_by_feature(const Ctx& c, const int32_t* rows, size_t count) {
  std::vector<int32_t>& start = c.bucket_start;
  start.assign(c.m + 1, 0);
  size_t total = 0;
  for (size_t r = 0; r < count; ++r) {
    for (uint16_t h : c.ones[rows[r]]) ++start[h + 1];
    total += c.ones[rows[r]].size();
  }
  for (int h = 0; h < c.m; ++h) start[h + 1] += start[h];
  c.bucket_fill.assign(start.begin(), start.end() - 1);
  return total;
}

template <int KP>
void accumulate_fixed(const Ctx& c, const int32_t* rows, size_t count, double* P) {
  const int m = c.m;
  const std::vector<int32_t>& start = c.bucket_start;
  std::vector<int32_t>& items = c.bucket_items;
  std::vector<int32_t>& fill = c.bucket_fill;
  items.resize(2 * bucket_by_feature(c, rows, count));
  for (size_t r = 0; r < count; ++r) {
    const std::vector<uint16_t>& o = c.ones[rows[r]];
    for (size_t a = 0; a < o.size(); ++a) {
      const int32_t at = fill[o[a]]++;
      items[2 * at] = rows[r];
      items[2 * at + 1] = (int32_t)a;
    }
  }
  for (int h = 0; h < m; ++h) {
    double* base = P + (size_t)h * m * KP;
    for (int32_t at = start[h]; at < start[h + 1]; ++at) {
      const int i = items[2 * at];
      const double* w = c.W.data() + (size_t)i * KP;
      const uint16_t* o = c.ones[i].data();
      const int L = (int)c.ones[i].size();
      typedef typename Lane<KP>::type V;
      constexpr int VW = Lane<KP>::width;
      V wl[KP / VW];
      for (int e = 0; e < KP / VW; ++e) wl[e] = *reinterpret_cast<const V*>(w + VW * e);
      for (int b = items[2 * at + 1]; b < L; ++b) {
        V* dst = reinterpret_cast<V*>(base + (size_t)o[b] * KP);
        for (int e = 0; e < KP / VW; ++e) dst[e] += wl[e];
      }
    }
  }
}

// Same sums as accumulate_fixed, as a blocked product: for every h, the rows with
// x_ih = 1 are streamed once per tile of TILE features k, and
// P[h][k] += sum_i x_ik * w_i accumulates in registers. This does about twice the
// arithmetic of the sparse loop but has no store-to-load dependency between rows,
// which is what limits the sparse loop.
template <int KP>
void accumulate_dense(const Ctx& c, const int32_t* rows, size_t count, double* P) {
  typedef typename Lane<KP>::type V;
  constexpr int VW = Lane<KP>::width;
  constexpr int NV = KP / VW;
  constexpr int TILE = 8;
  const int m = c.m, MP = c.m_pad;
  const std::vector<int32_t>& start = c.bucket_start;
  std::vector<int32_t>& items = c.bucket_items;
  std::vector<int32_t>& fill = c.bucket_fill;
  items.resize(bucket_by_feature(c, rows, count));
  for (size_t r = 0; r < count; ++r)
    for (uint16_t h : c.ones[rows[r]]) items[fill[h]++] = rows[r];
  const double* Xd = c.Xd.data();
  const double* W = c.W.data();
  for (int h = 0; h < m; ++h) {
    const int32_t* b = items.data() + start[h];
    const int nb = start[h + 1] - start[h];
    if (nb == 0) continue;
    double* base = P + (size_t)h * m * KP;
    for (int k0 = h / TILE * TILE; k0 < m; k0 += TILE) {
      V acc[TILE][NV];
      for (int t = 0; t < TILE; ++t)
        for (int e = 0; e < NV; ++e) acc[t][e] = V{} ;
      for (int r = 0; r < nb; ++r) {
        const int i = b[r];
        const double* xr = Xd + (size_t)i * MP + k0;
        V wv[NV];
        for (int e = 0; e < NV; ++e) wv[e] = *reinterpret_cast<const V*>(W + (size_t)i * KP + VW * e);
        for (int t = 0; t < TILE; ++t) {
          const double x = xr[t];
          for (int e = 0; e < NV; ++e) acc[t][e] += wv[e] * x;
        }
      }
      for (int t = 0; t < TILE; ++t) {
        const int k = k0 + t;
        if (k < h || k >= m) continue;
        V* dst = reinterpret_cast<V*>(base + (size_t)k * KP);
        for (int e = 0; e < NV; ++e) dst[e] += acc[t][e];
      }
    }
  }
}

// P (m x m x KP, upper triangle incl. diagonal) += pair statistics of `rows`.
void accumulate(const Ctx& c, const int32_t* rows, size_t count, double* P) {
  if (!c.Xd.empty()) {
    if (c.KP == 4) { accumulate_dense<4>(c, rows, count, P); return; }
    if (c.KP == 8) { accumulate_dense<8>(c, rows, count, P); return; }
  }
  switch (c.KP) {
    case 4: accumulate_fixed<4>(c, rows, count, P); return;
    case 8: accumulate_fixed<8>(c, rows, count, P); return;
    case 12: accumulate_fixed<12>(c, rows, count, P); return;
    case 16: accumulate_fixed<16>(c, rows, count, P); return;
    default: break;
  }
  const int m = c.m, KP = c.KP;
  for (size_t r = 0; r < count; ++r) {
    const int i = rows[r];
    const double* w = c.W.data() + (size_t)i * KP;
    const std::vector<uint16_t>& o = c.ones[i];
    const int L = (int)o.size();
    for (int a = 0; a < L; ++a) {
      double* base = P + (size_t)o[a] * m * KP;
      for (int b = a; b < L; ++b) {
        double* dst = base + (size_t)o[b] * KP;
        for (int e = 0; e < KP; ++e) dst[e] += w[e];
      }
    }
  }
}

void total(const Ctx& c, const int32_t* rows, size_t count, double* t) {
  std::fill(t, t + c.KP, 0.0);
  for (size_t r = 0; r < count; ++r) {
    const double* w = c.W.data() + (size_t)rows[r] * c.KP;
    for (int e = 0; e < c.KP; ++e) t[e] += w[e];
  }
}

// out = sum_j coef_j * in_j over the upper triangle (in may alias out).
void combine(const Ctx& c, double* out, std::initializer_list<std::pair<double, const double*>> in) {
  const int m = c.m, KP = c.KP;
  for (int h = 0; h < m; ++h) {
    const size_t lo = ((size_t)h * m + h) * KP, hi = ((size_t)h * m + m) * KP;
    bool first = true;
    for (const auto& term : in) {
      const double a = term.first;
      const double* src = term.second;
      if (first) {
        if (src != out)
          for (size_t x = lo; x < hi; ++x) out[x] = a * src[x];
        else if (a != 1.0)
          for (size_t x = lo; x < hi; ++x) out[x] *= a;
        first = false;
      } else {
        for (size_t x = lo; x < hi; ++x) out[x] += a * src[x];
      }
    }
  }
}

inline const double* pair_at(const Ctx& c, const double* P, int h, int k) {
  return h <= k ? P + ((size_t)h * c.m + k) * c.KP : P + ((size_t)k * c.m + h) * c.KP;
}

// A pair matrix given as a signed sum of up to four stored ones (upper triangles),
// so that sibling and quadrant statistics are read, never materialised.
struct Lin {
  int nt = 0;
  double coef[4] = {0, 0, 0, 0};
  const double* mat[4] = {nullptr, nullptr, nullptr, nullptr};
  Lin(std::initializer_list<std::pair<double, const double*>> terms) {
    for (const auto& t : terms) { coef[nt] = t.first; mat[nt] = t.second; ++nt; }
  }
  // out[e] = entry (h, k) for e < K, h <= k.
  inline void get(size_t offset, int K, double* out) const {
    const double* a = mat[0] + offset;
    switch (nt) {
      case 1:
        for (int e = 0; e < K; ++e) out[e] = a[e];
        return;
      case 2: {
        const double* b = mat[1] + offset;
        for (int e = 0; e < K; ++e) out[e] = coef[0] * a[e] + coef[1] * b[e];
        return;
      }
      case 3: {
        const double* b = mat[1] + offset;
        const double* c = mat[2] + offset;
        for (int e = 0; e < K; ++e) out[e] = coef[0] * a[e] + coef[1] * b[e] + coef[2] * c[e];
        return;
      }
      default: {
        const double* b = mat[1] + offset;
        const double* c = mat[2] + offset;
        const double* d = mat[3] + offset;
        for (int e = 0; e < K; ++e)
          out[e] = coef[0] * a[e] + coef[1] * b[e] + coef[2] * c[e] + coef[3] * d[e];
        return;
      }
    }
  }
};

// ------------------------------------------------------------ depth-2 solver

// Leaf costs of the four grandchildren of the pairs (h, k_j), j < len, of one set:
// q11 (SoA, stride m) holds the x_h = 1, x_k = 1 statistics, du (SoA, stride m) the
// x_k = 1 ones, r the x_h = 1 side and t the whole set; the other three quadrants
// follow by inclusion-exclusion inside the loops, never materialised. The best
// action is found by cross-multiplication (w_a / m_a > w_b / m_b <=> w_a m_b > w_b m_a
// for positive counts), leaving one division per leaf.
template <int MODE>
void quad_costs(Ctx& c, const double* q11, const double* du, const double* r, const double* t,
                int len, double* o11, double* o10, double* o01, double* o00) {
  typedef long long v4l __attribute__((vector_size(32)));
  const int S = c.ms, n = c.n;        // SoA stride (multiple of 4, >= len)
  const int nb = (len + 3) / 4;       // blocks of 4; lanes past len are ignored
  v4d* bw = reinterpret_cast<v4d*>(c.qbw.data());  // 4 quadrants x nb: best w (reward) / label sum
  v4d* bm = reinterpret_cast<v4d*>(c.qbm.data());  // its count (reward) / max label count
  const v4d init_w = MODE == 0 ? v4d{-1, -1, -1, -1} : v4d{0, 0, 0, 0};
  const v4d init_m = MODE == 0 ? v4d{1, 1, 1, 1} : v4d{0, 0, 0, 0};
  for (int x = 0; x < 4 * nb; ++x) { bw[x] = init_w; bm[x] = init_m; }
  const v4d half = {0.5, 0.5, 0.5, 0.5};
  for (int a = 0; a < n; ++a) {
    const v4d* w11 = reinterpret_cast<const v4d*>(q11 + a * S);
    const v4d* dw = reinterpret_cast<const v4d*>(du + a * S);
    const double rw = r[a], lw = t[a] - r[a];
    if (MODE == 0) {
      const int ma = c.mrow(a);
      const v4d* m11 = reinterpret_cast<const v4d*>(q11 + ma * S);
      const v4d* dm = reinterpret_cast<const v4d*>(du + ma * S);
      const double rm = r[ma], lm = t[ma] - r[ma];
      for (int j = 0; j < nb; ++j) {
        const v4d w = w11[j], mm = m11[j];
        const v4d ws[4] = {w, rw - w, dw[j] - w, lw - (dw[j] - w)};
        const v4d ms[4] = {mm, rm - mm, dm[j] - mm, lm - (dm[j] - mm)};
        for (int q = 0; q < 4; ++q) {
          v4d& BW = bw[q * nb + j];
          v4d& BM = bm[q * nb + j];
          const v4l take = (ms[q] > half) & (ws[q] * BM > BW * ms[q]);
          BW = take ? ws[q] : BW;
          BM = take ? ms[q] : BM;
        }
      }
    } else {
      for (int j = 0; j < nb; ++j) {
        const v4d w = w11[j];
        const v4d ws[4] = {w, rw - w, dw[j] - w, lw - (dw[j] - w)};
        for (int q = 0; q < 4; ++q) {
          bw[q * nb + j] += ws[q];
          bm[q * nb + j] = bm[q * nb + j] > ws[q] ? bm[q * nb + j] : ws[q];
        }
      }
    }
  }
  const v4d* c11 = reinterpret_cast<const v4d*>(q11 + c.CNT * S);
  const v4d* dc = reinterpret_cast<const v4d*>(du + c.CNT * S);
  const double rc = r[c.CNT], lc = t[c.CNT] - r[c.CNT];
  const v4d pen = {c.pen, c.pen, c.pen, c.pen};
  const v4d inf = {INF, INF, INF, INF};
  const v4d zero = {0, 0, 0, 0};
  double* outs[4] = {o11, o10, o01, o00};
  for (int j = 0; j < nb; ++j) {
    const v4d ns[4] = {c11[j], rc - c11[j], dc[j] - c11[j], lc - (dc[j] - c11[j])};
    for (int q = 0; q < 4; ++q) {
      const v4d BW = bw[q * nb + j], BM = bm[q * nb + j];
      v4d cost;
      if (MODE == 0) {
        const v4d score = BW < zero ? zero : ns[q] * BW / BM;
        cost = ns[q] - score + pen;
      } else {
        cost = BW - BM + pen;
      }
      *reinterpret_cast<v4d*>(outs[q] + 4 * j) = ns[q] > half ? cost : inf;
    }
  }
}

// Best tree of depth <= 2 on a set whose pair matrix is P and total t.
// Each unordered pair {h, k} yields four grandchild leaves (x_h, x_k in {0,1}^2)
// that serve both roots: root h splitting its sides on k, and root k splitting on h.
D2 solve2(Ctx& c, const Lin& P, const double* t) {
  D2 res;
  res.cost = leaf_cost(c, t);
  const int m = c.m, K = c.K, KP = c.KP;
  if (t[c.CNT] < 1.5) return res;
  // Any split costs at least slack + 2 pen (per-sample bound): a leaf at or below that is optimal.
  // (Without a slack entry, 0 is the weaker but still valid slack.)
  if (res.cost <= (c.SLK >= 0 ? t[c.SLK] : 0.0) + 2 * c.pen) return res;
  const double cnt = t[c.CNT];
  // Diagonal (x_h = 1 statistics), AoS, for every feature.
  double* dg = c.dg.data();
  for (int h = 0; h < m; ++h) P.get(((size_t)h * m + h) * KP, K, dg + (size_t)h * KP);
  std::vector<int>& usable = c.usable;
  usable.clear();
  for (int h = 0; h < m; ++h) {
    const double n1 = dg[(size_t)h * KP + c.CNT];
    if (n1 > 0.5 && cnt - n1 > 0.5) usable.push_back(h);
  }
  const int U = (int)usable.size();
  // The same in usable order, SoA.
  double* Du = c.diag.data();
  const int S = c.ms;
  for (int j = 0; j < U; ++j) {
    const double* d = dg + (size_t)usable[j] * KP;
    for (int e = 0; e < K; ++e) Du[e * S + j] = d[e];
  }
  std::vector<double>& side = c.side;  // per usable index: best right, best left
  std::vector<int>& sk = c.side_k;     // per usable index: split of the right / left side (-1 = leaf)
  double* tmp = c.tmp.data();
  for (int j = 0; j < U; ++j) {
    const double* d = dg + (size_t)usable[j] * KP;
    side[2 * j + 0] = leaf_cost(c, d);
    for (int e = 0; e < K; ++e) tmp[e] = t[e] - d[e];
    side[2 * j + 1] = leaf_cost(c, tmp);
    sk[2 * j] = sk[2 * j + 1] = -1;
  }
  double* q11 = c.s11.data();
  double* o11 = c.c1.data();
  double* o10 = c.c2.data();
  double* o01 = c.c3.data();
  double* o00 = c.c4.data();
  for (int ih = 0; ih + 1 < U; ++ih) {
    const int h = usable[ih];
    const int len = U - ih - 1;
    for (int j = 0; j < len; ++j) {
      P.get(((size_t)h * m + usable[ih + 1 + j]) * KP, K, tmp);
      for (int e = 0; e < K; ++e) q11[e * S + j] = tmp[e];
    }
    const double* r = dg + (size_t)h * KP;
    if (c.mode == 0) quad_costs<0>(c, q11, Du + ih + 1, r, t, len, o11, o10, o01, o00);
    else quad_costs<1>(c, q11, Du + ih + 1, r, t, len, o11, o10, o01, o00);
    double* sh = &side[2 * ih];
    for (int j = 0; j < len; ++j) {
      const int jk = ih + 1 + j;
      double* sq = &side[2 * jk];
      const double hr = o11[j] + o10[j], hl = o01[j] + o00[j];  // root h, sides split on k
      const double kr = o11[j] + o01[j], kl = o10[j] + o00[j];  // root k, sides split on h
      if (hr < sh[0]) { sh[0] = hr; sk[2 * ih] = usable[jk]; }
      if (hl < sh[1]) { sh[1] = hl; sk[2 * ih + 1] = usable[jk]; }
      if (kr < sq[0]) { sq[0] = kr; sk[2 * jk] = h; }
      if (kl < sq[1]) { sq[1] = kl; sk[2 * jk + 1] = h; }
    }
  }
  for (int j = 0; j < U; ++j) {
    const double v = side[2 * j + 0] + side[2 * j + 1];
    if (v < res.cost) { res.cost = v; res.h = usable[j]; res.kr = sk[2 * j]; res.kl = sk[2 * j + 1]; }
  }
  return res;
}

Struct d2_struct(const D2& d) {
  Struct s;
  if (d.h < 0) return s;
  s.code = {d.h};
  if (d.kl < 0) s.code.push_back(-1); else { s.code.push_back(d.kl); s.code.push_back(-1); s.code.push_back(-1); }
  if (d.kr < 0) s.code.push_back(-1); else { s.code.push_back(d.kr); s.code.push_back(-1); s.code.push_back(-1); }
  return s;
}

Struct join(int f, const Struct& a, const Struct& b) {
  Struct s;
  s.code.clear();
  s.code.reserve(1 + a.code.size() + b.code.size());
  s.code.push_back(f);
  s.code.insert(s.code.end(), a.code.begin(), a.code.end());
  s.code.insert(s.code.end(), b.code.begin(), b.code.end());
  return s;
}

// ------------------------------------------------------------ kernels

std::vector<double> vec_total(const Ctx& c, const std::vector<int32_t>& rows) {
  std::vector<double> t(c.KP);
  total(c, rows.data(), rows.size(), t.data());
  return t;
}

void split_rows(const Ctx& c, const std::vector<int32_t>& rows, int f,
                std::vector<int32_t>& r0, std::vector<int32_t>& r1) {
  r0.clear(); r1.clear();
  for (int32_t i : rows) (c.X[(size_t)i * c.m + f] ? r1 : r0).push_back(i);
}

Result solve_depth1(Ctx& c, const std::vector<int32_t>& rows, const std::vector<double>& t) {
  Result res;
  res.cost = leaf_cost(c, t.data());
  const int m = c.m, KP = c.KP;
  std::vector<double> S((size_t)m * KP, 0.0);
  for (int32_t i : rows) {
    const double* w = c.W.data() + (size_t)i * KP;
    for (uint16_t f : c.ones[i])
      for (int e = 0; e < KP; ++e) S[(size_t)f * KP + e] += w[e];
  }
  std::vector<double> z(KP);
  for (int f = 0; f < m; ++f) {
    const double* o = &S[(size_t)f * KP];
    if (o[c.CNT] < 0.5 || t[c.CNT] - o[c.CNT] < 0.5) continue;
    for (int e = 0; e < KP; ++e) z[e] = t[e] - o[e];
    const double v = leaf_cost(c, o) + leaf_cost(c, z.data());
    if (v < res.cost) { res.cost = v; res.tree.code = {f, -1, -1}; }
  }
  res.lb = res.cost;
  return res;
}

Result solve_depth2(Ctx& c, const std::vector<int32_t>& rows, const std::vector<double>& t) {
  std::vector<double> P((size_t)c.m * c.m * c.KP, 0.0);
  accumulate(c, rows.data(), rows.size(), P.data());
  D2 d = solve2(c, Lin{{1.0, P.data()}}, t.data());
  Result res;
  res.cost = res.lb = d.cost;
  res.tree = d2_struct(d);
  return res;
}

Result solve_depth3(Ctx& c, const std::vector<int32_t>& rows, const std::vector<double>& t) {
  const int m = c.m, KP = c.KP;
  const size_t PS = (size_t)m * m * KP;
  Result res;
  res.cost = leaf_cost(c, t.data());
  double lb = res.cost;
  const double split_lb = slack_sum(c, rows) + 2 * c.pen;
  std::vector<double> P(PS, 0.0), A(PS);
  accumulate(c, rows.data(), rows.size(), P.data());
  std::vector<int32_t> r0, r1;
  std::vector<double> t0(KP), t1(KP);
  for (int g = 0; g < m; ++g) {
    const double* dg = pair_at(c, P.data(), g, g);
    const double n1 = dg[c.CNT], n0 = t[c.CNT] - n1;
    if (n1 < 0.5 || n0 < 0.5) continue;
    if (c.expired()) { lb = std::min(lb, split_lb); res.complete = false; continue; }
    split_rows(c, rows, g, r0, r1);
    // Scan the smaller child into A; the sibling is P - A.
    std::fill(A.begin(), A.end(), 0.0);
    const bool one_smaller = r1.size() <= r0.size();
    const std::vector<int32_t>& small = one_smaller ? r1 : r0;
    accumulate(c, small.data(), small.size(), A.data());
    const Lin direct{{1.0, A.data()}};
    const Lin sibling{{1.0, P.data()}, {-1.0, A.data()}};
    for (int e = 0; e < KP; ++e) { t1[e] = dg[e]; t0[e] = t[e] - dg[e]; }
    D2 d1 = solve2(c, one_smaller ? direct : sibling, t1.data());
    D2 d0 = solve2(c, one_smaller ? sibling : direct, t0.data());
    const double v = d0.cost + d1.cost;
    lb = std::min(lb, v);
    if (v < res.cost) { res.cost = v; res.tree = join(g, d2_struct(d0), d2_struct(d1)); }
  }
  res.lb = res.complete ? res.cost : std::min(lb, res.cost);
  return res;
}

struct Kernel4Buffers {
  std::vector<double> PS, P1, Q;
};

Result solve_depth4(Ctx& c, const std::vector<int32_t>& rows, const std::vector<double>& t,
                    Kernel4Buffers& buf) {
  const int m = c.m, KP = c.KP;
  const size_t PSZ = (size_t)m * m * KP;
  Result res;
  res.cost = leaf_cost(c, t.data());
  const double N = t[c.CNT];
  buf.PS.assign(PSZ, 0.0);
  buf.P1.assign(PSZ * m, 0.0);
  buf.Q.resize(PSZ);
  double* PS = buf.PS.data();
  accumulate(c, rows.data(), rows.size(), PS);
  std::vector<char> usable(m, 0);
  std::vector<std::vector<int32_t>> side1(m), side0(m);
  for (int f = 0; f < m; ++f) {
    const double n1 = pair_at(c, PS, f, f)[c.CNT];
    if (n1 < 0.5 || N - n1 < 0.5) continue;
    usable[f] = 1;
    split_rows(c, rows, f, side0[f], side1[f]);
    double* P1 = buf.P1.data() + PSZ * f;
    if (side1[f].size() <= side0[f].size()) {
      accumulate(c, side1[f].data(), side1[f].size(), P1);
    } else {
      accumulate(c, side0[f].data(), side0[f].size(), P1);
      combine(c, P1, {{-1.0, P1}, {1.0, PS}});
    }
  }
  // Depth-3 children: best[f][v] over splits g, their structures.
  std::vector<double> d3cost(2 * m);
  std::vector<Struct> d3tree(2 * m);
  std::vector<double> tq(4 * KP);
  for (int f = 0; f < m; ++f)
    for (int v = 0; v < 2; ++v) {
      std::vector<double> tv(KP);
      const double* d = pair_at(c, PS, f, f);
      for (int e = 0; e < KP; ++e) tv[e] = v ? d[e] : t[e] - d[e];
      d3cost[2 * f + v] = usable[f] ? leaf_cost(c, tv.data()) : INF;
      d3tree[2 * f + v] = Struct();
    }
  // The depth-2 results of the quadrants of pair (f, g), needed by both d3 nodes.
  std::vector<int32_t> scan;
  int done_upto = -1;  // every d3 node of features <= done_upto is final
  bool stopped = false;
  for (int f = 0; f < m && !stopped; ++f) {
    if (!usable[f]) { done_upto = f; continue; }
    for (int g = f + 1; g < m; ++g) {
      if (!usable[g]) continue;
      if (c.expired()) { stopped = true; break; }
      const double* pfg = pair_at(c, PS, f, g);
      const double* pff = pair_at(c, PS, f, f);
      const double* pgg = pair_at(c, PS, g, g);
      // Quadrant totals, index 2 * v + u for x_f = v, x_g = u.
      for (int e = 0; e < KP; ++e) {
        tq[3 * KP + e] = pfg[e];
        tq[2 * KP + e] = pff[e] - pfg[e];
        tq[1 * KP + e] = pgg[e] - pfg[e];
        tq[0 * KP + e] = t[e] - pff[e] - pgg[e] + pfg[e];
      }
      int q = 0;
      for (int j = 1; j < 4; ++j) if (tq[j * KP + c.CNT] < tq[q * KP + c.CNT]) q = j;
      const int v = q >> 1, u = q & 1;
      // Rows of the smallest quadrant, scanned from the smaller side list.
      const std::vector<int32_t>& src = (v ? side1[f] : side0[f]).size() <= (u ? side1[g] : side0[g]).size()
                                            ? (v ? side1[f] : side0[f]) : (u ? side1[g] : side0[g]);
      scan.clear();
      for (int32_t i : src)
        if (c.X[(size_t)i * m + f] == v && c.X[(size_t)i * m + g] == u) scan.push_back(i);
      double* Q = buf.Q.data();
      std::fill(Q, Q + PSZ, 0.0);
      accumulate(c, scan.data(), scan.size(), Q);
      const double* P1f = buf.P1.data() + PSZ * f;
      const double* P1g = buf.P1.data() + PSZ * g;
      // The four quadrants (index 2 v + u) from the scanned one by inclusion-exclusion:
      // Q10 = P1f - Q11, Q01 = P1g - Q11, Q00 = PS - P1f - P1g + Q11.
      const Lin quads[4][4] = {
          {Lin{{1.0, Q}, {-1.0, PS}, {1.0, P1f}, {1.0, P1g}},  // q = 0: scanned Q00
           Lin{{1.0, PS}, {-1.0, P1g}, {-1.0, Q}}, Lin{{1.0, PS}, {-1.0, P1f}, {-1.0, Q}}, Lin{{1.0, Q}}},
          {Lin{{1.0, P1g}, {-1.0, Q}}, Lin{{1.0, P1f}, {-1.0, P1g}, {1.0, Q}},  // q = 1: scanned Q01
           Lin{{1.0, Q}}, Lin{{1.0, PS}, {-1.0, P1f}, {-1.0, Q}}},
          {Lin{{1.0, P1f}, {-1.0, Q}}, Lin{{1.0, Q}},  // q = 2: scanned Q10
           Lin{{1.0, P1g}, {-1.0, P1f}, {1.0, Q}}, Lin{{1.0, PS}, {-1.0, P1g}, {-1.0, Q}}},
          {Lin{{1.0, Q}}, Lin{{1.0, P1f}, {-1.0, Q}}, Lin{{1.0, P1g}, {-1.0, Q}},  // q = 3: scanned Q11
           Lin{{1.0, PS}, {-1.0, P1f}, {-1.0, P1g}, {1.0, Q}}}};
      // quads[q] lists Q11, Q10, Q01, Q00; reorder to quadrant index 2 v + u.
      const Lin* mats[4] = {&quads[q][3], &quads[q][2], &quads[q][1], &quads[q][0]};
      D2 r[4];
      for (int j = 0; j < 4; ++j) {
        if (tq[j * KP + c.CNT] < 0.5) { r[j].cost = INF; continue; }
        r[j] = solve2(c, *mats[j], &tq[j * KP]);
      }
      // Node x_f = v split on g: children quadrants (v, 0), (v, 1).
      for (int vv = 0; vv < 2; ++vv) {
        const D2& a = r[2 * vv + 0];
        const D2& b = r[2 * vv + 1];
        const double val = a.cost + b.cost;
        if (val < d3cost[2 * f + vv]) {
          d3cost[2 * f + vv] = val;
          d3tree[2 * f + vv] = join(g, d2_struct(a), d2_struct(b));
        }
      }
      // Node x_g = u split on f: children quadrants (0, u), (1, u).
      for (int uu = 0; uu < 2; ++uu) {
        const D2& a = r[0 + uu];
        const D2& b = r[2 + uu];
        const double val = a.cost + b.cost;
        if (val < d3cost[2 * g + uu]) {
          d3cost[2 * g + uu] = val;
          d3tree[2 * g + uu] = join(f, d2_struct(a), d2_struct(b));
        }
      }
    }
    if (!stopped) done_upto = f;
  }
  // Root: every d3 value is a real tree (an upper bound), exact once its feature is done.
  double lb = res.cost;
  const double split_lb = slack_sum(c, rows) + 2 * c.pen;
  res.complete = !stopped;
  for (int f = 0; f < m; ++f) {
    if (!usable[f]) continue;
    const double val = d3cost[2 * f] + d3cost[2 * f + 1];
    if (val < res.cost) { res.cost = val; res.tree = join(f, d3tree[2 * f], d3tree[2 * f + 1]); }
    lb = std::min(lb, f <= done_upto ? val : split_lb);
  }
  res.lb = res.complete ? res.cost : std::min(lb, res.cost);
  return res;
}

// ------------------------------------------------------------ general recursion

struct Search {
  Ctx& c;
  int max_depth;
  bool use_kernel4;
  Kernel4Buffers buf4;
  std::map<std::vector<int32_t>, Result> cache;

  Result solve(const std::vector<int32_t>& rows, int depth, std::vector<int32_t>& key) {
    std::vector<double> t = vec_total(c, rows);
    Result leaf;
    leaf.cost = leaf.lb = leaf_cost(c, t.data());
    if (depth == 0 || rows.size() < 2) return leaf;
    // A split costs at least slack + 2 pen (per-sample bound): then the leaf is optimal.
    const double split_lb = slack_sum(c, rows) + 2 * c.pen;
    if (leaf.cost <= split_lb) return leaf;
    if (c.expired()) { leaf.lb = std::min(leaf.cost, split_lb); leaf.complete = false; return leaf; }
    if (depth == 1) return solve_depth1(c, rows, t);
    if (depth == 2) return solve_depth2(c, rows, t);
    if (depth == 3) return solve_depth3(c, rows, t);
    if (depth == 4 && use_kernel4) return solve_depth4(c, rows, t, buf4);
    std::vector<int32_t> sorted = key;
    std::sort(sorted.begin(), sorted.end());
    auto it = cache.find(sorted);
    if (it != cache.end()) return it->second;
    Result res = leaf;
    double lb = leaf.cost;
    std::vector<int32_t> r0, r1;
    for (int f = 0; f < c.m; ++f) {
      split_rows(c, rows, f, r0, r1);
      if (r0.empty() || r1.empty()) continue;
      if (c.expired()) { res.complete = false; lb = std::min(lb, split_lb); continue; }
      key.push_back(2 * f);
      Result a = solve(r0, depth - 1, key);
      key.back() = 2 * f + 1;
      Result b = solve(r1, depth - 1, key);
      key.pop_back();
      if (!a.complete || !b.complete) res.complete = false;
      lb = std::min(lb, a.lb + b.lb);
      if (a.cost + b.cost < res.cost) { res.cost = a.cost + b.cost; res.tree = join(f, a.tree, b.tree); }
    }
    res.lb = res.complete ? res.cost : std::min(lb, res.cost);
    if (res.complete) cache.emplace(std::move(sorted), res);
    return res;
  }
};

}  // namespace

extern "C" {

// Returns 1 when proven optimal, 0 when the deadline stopped the search (best found),
// -1 when `out` is too small. `W` is N x K (K = 2n + 2: see the header comment),
// `time_limit` < 0 means none. The tree is written to `out` in preorder
// (feature index or -1 for a leaf), its length to *out_len.
int itrs_tree_search(int N, int m, int n, const uint8_t* X, const double* W, int mode, double pen,
                     int max_depth, double time_limit, int kernel4_max_mb, int32_t* out, int out_cap,
                     int* out_len, double* out_cost, double* out_lb) {
  Ctx c;
  c.N = N; c.m = m; c.n = n; c.mode = mode; c.pen = pen; c.X = X;
  const int KIN = 2 * n + 2;  // input layout: w_a, m_a, count, slack
  bool full = true;
  for (int i = 0; i < N && full; ++i)
    for (int a = 0; a < n; ++a)
      if (W[(size_t)i * KIN + n + a] != 1.0) { full = false; break; }
  const bool keep_m = mode == 0 && !full;
  c.MOFF = keep_m ? n : -1;
  c.CNT = keep_m ? 2 * n : n;
  c.SLK = pen > 0 ? c.CNT + 1 : -1;
  c.K = c.CNT + 1 + (c.SLK >= 0 ? 1 : 0);
  c.KP = (c.K + 3) / 4 * 4;
  c.W.assign((size_t)N * c.KP, 0.0);
  c.slk.resize(N);
  for (int i = 0; i < N; ++i) {
    const double* in = W + (size_t)i * KIN;
    double* o = c.W.data() + (size_t)i * c.KP;
    for (int a = 0; a < n; ++a) o[a] = in[a];
    if (keep_m)
      for (int a = 0; a < n; ++a) o[n + a] = in[n + a];
    o[c.CNT] = in[2 * n];
    c.slk[i] = in[2 * n + 1];
    if (c.SLK >= 0) o[c.SLK] = in[2 * n + 1];
  }
  c.m_pad = (m + 7) / 8 * 8;
  if ((double)N * c.m_pad * 8.0 <= 512.0 * (1 << 20) && (c.KP == 4 || c.KP == 8)) {
    c.Xd.assign((size_t)N * c.m_pad, 0.0);
    for (int i = 0; i < N; ++i)
      for (int f = 0; f < m; ++f) c.Xd[(size_t)i * c.m_pad + f] = X[(size_t)i * m + f] ? 1.0 : 0.0;
  }
  c.ones.resize(N);
  for (int i = 0; i < N; ++i)
    for (int f = 0; f < m; ++f)
      if (X[(size_t)i * m + f]) c.ones[i].push_back((uint16_t)f);
  c.ms = (m + 3) / 4 * 4 + 4;  // SoA stride: room for the tail block of 4 at any offset
  for (auto* v : {&c.s11, &c.diag}) v->assign((size_t)c.K * c.ms + 8, 0.0);
  for (auto* v : {&c.qbw, &c.qbm}) v->assign(4 * (size_t)c.ms, 0.0);
  c.tmp.assign(c.KP, 0.0);
  c.dg.assign((size_t)m * c.KP, 0.0);
  for (auto* v : {&c.c1, &c.c2, &c.c3, &c.c4}) v->assign(c.ms, 0.0);
  c.side.assign(2 * (size_t)m, 0.0);
  c.side_k.assign(2 * (size_t)m, -1);
  if (time_limit >= 0) {
    c.has_deadline = true;
    c.deadline = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                    std::chrono::duration<double>(time_limit));
  }
  const double kernel4_mb = (double)m * m * m * c.KP * 8.0 / (1 << 20);
  Search s{c, max_depth, kernel4_mb <= kernel4_max_mb, {}, {}};
  std::vector<int32_t> rows(N);
  for (int i = 0; i < N; ++i) rows[i] = i;
  std::vector<int32_t> key;
  Result r;
  if (c.has_deadline && max_depth > 2) {
    // Under a deadline, deepen iteratively: each completed shallower optimum is a
    // tree within max_depth, so a time-out at depth d still returns the depth-(d-1)
    // optimum or better. Only the max_depth run's bound bounds the real optimum
    // (a shallower optimum is an upper, not a lower, bound on it); if that run is
    // never reached the per-sample bound of the root is used.
    Result best;
    bool reached = false;
    for (int d = 2; d <= max_depth; ++d) {
      s.cache.clear();
      Result rd = s.solve(rows, d, key);
      if (rd.cost < best.cost) { best.cost = rd.cost; best.tree = rd.tree; }
      if (d == max_depth) { reached = true; best.lb = rd.lb; best.complete = rd.complete; }
      if (!rd.complete) break;
    }
    if (!reached) {
      std::vector<double> t = vec_total(c, rows);
      best.lb = std::min(leaf_cost(c, t.data()), slack_sum(c, rows) + 2 * c.pen);
      best.complete = false;
    }
    best.lb = std::min(best.lb, best.cost);
    r = best;
  } else {
    r = s.solve(rows, max_depth, key);
  }
  if ((int)r.tree.code.size() > out_cap) return -1;
  std::copy(r.tree.code.begin(), r.tree.code.end(), out);
  *out_len = (int)r.tree.code.size();
  *out_cost = r.cost;
  *out_lb = r.lb;
  return r.complete ? 1 : 0;
}

}  // extern "C"
