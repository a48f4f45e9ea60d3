//! Census transform and the Hamming matching cost (Zabih & Woodfill 1994), robust to the gain
//! and exposure differences between two frames taken at different moments.

use image::GrayImage;
use multiversion::multiversion;
use rayon::prelude::*;

/// Census window: 9 wide, 7 high, 62 comparisons (every neighbour but the centre; costs are
/// 0..=62).
pub const WINDOW_W: i32 = 9;
pub const WINDOW_H: i32 = 7;
/// Largest census cost.
pub const MAX_COST: u8 = 62;

/// Census descriptor per pixel: bit k is set when neighbour k is darker than the centre. Pixels
/// outside the image are replaced by the nearest edge pixel.
pub fn census(img: &GrayImage) -> Vec<u64> {
    let mut out = Vec::new();
    census_into(img, &mut out);
    out
}

/// [`census`] into a reused buffer.
pub fn census_into(img: &GrayImage, out: &mut Vec<u64>) {
    census_window_into(img, WINDOW_W as usize, WINDOW_H as usize, out);
}

/// Number of comparisons (the largest cost) of a `ww` x `wh` census window: every neighbour
/// but the centre (62 for 9x7).
pub fn window_bits(ww: usize, wh: usize) -> u8 {
    (ww * wh - 1) as u8
}

/// [`census`] with an odd `ww` x `wh` window of at most 63 neighbours (9x7, 7x7, 7x5, 5x5 …).
pub fn census_window_into(img: &GrayImage, ww: usize, wh: usize, out: &mut Vec<u64>) {
    assert!(
        ww % 2 == 1 && wh % 2 == 1 && ww * wh <= 64,
        "census window {ww}x{wh}"
    );
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (rx, ry) = (ww / 2, wh / 2);
    // Edge-replicated copy, so every window is a plain slice. The copy is kept per thread:
    // fresh memory would be page-faulted in on every call.
    thread_local! {
        static PAD: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    let pw = w + 2 * rx;
    let px = img.as_raw();
    crate::with_scratch(&PAD, |pad| {
        // Every value is written below: taking a prefix, a smaller image (the coarse level)
        // between two full ones costs no re-zeroing.
        let n = pw * (h + 2 * ry);
        if pad.len() < n {
            pad.resize(n, 0);
        }
        let pad = &mut pad[..n];
        for (py, prow) in pad.chunks_mut(pw).enumerate() {
            let src = &px[py.saturating_sub(ry).min(h - 1) * w..][..w];
            prow[..rx].fill(src[0]);
            prow[rx..rx + w].copy_from_slice(src);
            prow[rx + w..].fill(src[w - 1]);
        }
        // Every value is written by `census_row` (a kept buffer of this size is not zeroed).
        out.resize(w * h, 0);
        let pad: &[u8] = pad;
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            #[cfg(target_arch = "x86_64")]
            if row.len() >= 64 && has_avx512bw() {
                // SAFETY: only with AVX-512 F/BW, which the CPU reports.
                unsafe { census_row_avx512(pad, pw, y, rx, ry, row) };
                return;
            }
            census_row(pad, pw, y, rx, ry, row)
        });
    });
}

/// Whether the CPU has AVX-512 F and BW (the census and the weighted median's weight lookup).
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512bw() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
}

/// The neighbour offsets of row `y`'s census windows in `pad` (row width `pw`), in bit order:
/// every pixel of the window but the centre.
fn window_offsets(pw: usize, y: usize, rx: usize, ry: usize) -> Vec<usize> {
    let mut offsets = Vec::with_capacity(64);
    for dy in 0..2 * ry + 1 {
        for dx in 0..2 * rx + 1 {
            if !(dy == ry && dx == rx) {
                offsets.push((y + dy) * pw + dx);
            }
        }
    }
    offsets
}

/// [`census_row`] with AVX-512, 64 pixels at a time, for rows of at least 64: each of the
/// (up to) eight bytes of a descriptor is built in a register, its comparisons going straight
/// into mask registers, and the eight byte planes are transposed into the 64 descriptors in
/// registers (unpacks, then 128-bit lane shuffles). The last block overlaps the one before
/// (a descriptor depends only on its window).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn census_row_avx512(
    pad: &[u8],
    pw: usize,
    y: usize,
    rx: usize,
    ry: usize,
    row: &mut [u64],
) {
    use std::arch::x86_64::*;
    const N: usize = 64;
    let w = row.len();
    let offsets = window_offsets(pw, y, rx, ry);
    let centre = (y + ry) * pw + rx;
    assert!(w >= N && offsets.len() <= 64);
    assert!(offsets.iter().chain([&centre]).all(|&o| o + w <= pad.len()));
    let mut x = 0;
    loop {
        let x0 = x.min(w - N);
        // SAFETY (whole block): 64-byte loads at o + x0 with x0 + 64 <= w and o + w <=
        // pad.len() (asserted), and 64-bit stores at x0 .. x0 + 64 <= w of `row`; AVX-512
        // F/BW is enabled here and checked by the caller.
        unsafe {
            let load = |o: usize| _mm512_loadu_si512(pad.as_ptr().add(o + x0) as *const _);
            let c = load(centre);
            // Byte j of every descriptor: comparisons 8j .. 8j + 8. Written out by a macro:
            // built by `array::from_fn`, the closure was not inlined, and each comparison's
            // byte went to memory.
            macro_rules! byte {
                ($j:expr) => {{
                    let mut v = _mm512_setzero_si512();
                    for (bit, &o) in offsets.iter().enumerate().skip(8 * $j).take(8) {
                        let darker = _mm512_cmplt_epu8_mask(load(o), c);
                        v = _mm512_mask_add_epi8(v, darker, v, _mm512_set1_epi8(1 << (bit % 8)));
                    }
                    v
                }};
            }
            let a: [__m512i; 8] = [
                byte!(0),
                byte!(1),
                byte!(2),
                byte!(3),
                byte!(4),
                byte!(5),
                byte!(6),
                byte!(7),
            ];
            // Transpose: per 128-bit lane (16 pixels), bytes → pairs → quads → descriptors.
            let t: [__m512i; 8] = std::array::from_fn(|i| {
                let (p, q) = (a[i & !1], a[i | 1]);
                if i % 2 == 0 {
                    _mm512_unpacklo_epi8(p, q)
                } else {
                    _mm512_unpackhi_epi8(p, q)
                }
            });
            // u[4g + k]: pixels 4k .. 4k + 4 of each lane, bytes 4g .. 4g + 4.
            let u: [__m512i; 8] = std::array::from_fn(|i| {
                let (g, k) = (i / 4, i % 4);
                let (p, q) = (t[4 * g + k / 2], t[4 * g + 2 + k / 2]);
                if k % 2 == 0 {
                    _mm512_unpacklo_epi16(p, q)
                } else {
                    _mm512_unpackhi_epi16(p, q)
                }
            });
            // v[k]: pixels 2k, 2k + 1 of each lane, all eight bytes.
            let v: [__m512i; 8] = std::array::from_fn(|k| {
                let (p, q) = (u[k / 2], u[4 + k / 2]);
                if k % 2 == 0 {
                    _mm512_unpacklo_epi32(p, q)
                } else {
                    _mm512_unpackhi_epi32(p, q)
                }
            });
            // Pixels 16L + 8h .. + 8 are lane L of v[4h .. 4h + 4].
            for h in 0..2 {
                let [v0, v1, v2, v3] = [v[4 * h], v[4 * h + 1], v[4 * h + 2], v[4 * h + 3]];
                let (lo01, hi01) = (
                    _mm512_shuffle_i64x2::<0x44>(v0, v1),
                    _mm512_shuffle_i64x2::<0xEE>(v0, v1),
                );
                let (lo23, hi23) = (
                    _mm512_shuffle_i64x2::<0x44>(v2, v3),
                    _mm512_shuffle_i64x2::<0xEE>(v2, v3),
                );
                let lanes = [
                    _mm512_shuffle_i64x2::<0x88>(lo01, lo23),
                    _mm512_shuffle_i64x2::<0xDD>(lo01, lo23),
                    _mm512_shuffle_i64x2::<0x88>(hi01, hi23),
                    _mm512_shuffle_i64x2::<0xDD>(hi01, hi23),
                ];
                for (l, d) in lanes.into_iter().enumerate() {
                    _mm512_storeu_si512(row.as_mut_ptr().add(x0 + 16 * l + 8 * h) as *mut _, d);
                }
            }
        }
        if x0 + N == w {
            break;
        }
        x += N;
    }
}

/// One row of census descriptors, built a byte (8 comparisons) at a time over the whole row —
/// u8 comparisons vectorise 32 to an AVX2 register — and then put together into u64s.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl",
    "x86_64+avx2",
    "x86_64+sse4.1",
    "aarch64+neon"
))]
fn census_row(pad: &[u8], pw: usize, y: usize, rx: usize, ry: usize, row: &mut [u64]) {
    let w = row.len();
    let centre = &pad[(y + ry) * pw + rx..][..w];
    let offsets = window_offsets(pw, y, rx, ry);
    // The first comparison of a byte and the first byte of a descriptor are written, the
    // rest or-ed in: no buffer needs clearing first.
    if offsets.is_empty() {
        // A 1x1 window: no comparisons.
        row.fill(0);
        return;
    }
    let mut bytes = vec![0u8; w];
    for (byte_index, group) in offsets.chunks(8).enumerate() {
        for (bit, &off) in group.iter().enumerate() {
            let nb = &pad[off..][..w];
            if bit == 0 {
                for x in 0..w {
                    bytes[x] = (nb[x] < centre[x]) as u8;
                }
            } else {
                for x in 0..w {
                    bytes[x] |= ((nb[x] < centre[x]) as u8) << bit;
                }
            }
        }
        if byte_index == 0 {
            for x in 0..w {
                row[x] = bytes[x] as u64;
            }
        } else {
            for x in 0..w {
                row[x] |= (bytes[x] as u64) << (8 * byte_index);
            }
        }
    }
}

/// One row of the cost volume: `out[x * d_count + d] = popcount(left[x] ^ right[x - d])`,
/// `MAX_COST` where `x - d` falls outside the image.
// With AVX-512's vector popcount (VPOPCNTQ), eight costs an instruction.
#[multiversion(targets(
    "x86_64+avx512f+avx512vl+avx512bw+avx512vpopcntdq+popcnt",
    "x86_64+avx2+popcnt",
    "x86_64+sse4.2+popcnt",
    "aarch64+neon"
))]
pub fn cost_row(left: &[u64], right: &[u64], d_count: usize, out: &mut [u8]) {
    match d_count {
        16 => cost_row_impl::<16>(left, right, d_count, out),
        32 => cost_row_impl::<32>(left, right, d_count, out),
        48 => cost_row_impl::<48>(left, right, d_count, out),
        64 => cost_row_impl::<64>(left, right, d_count, out),
        80 => cost_row_impl::<80>(left, right, d_count, out),
        96 => cost_row_impl::<96>(left, right, d_count, out),
        128 => cost_row_impl::<128>(left, right, d_count, out),
        _ => cost_row_impl::<0>(left, right, d_count, out),
    }
}

#[inline(always)]
fn cost_row_impl<const D: usize>(left: &[u64], right: &[u64], d_count: usize, out: &mut [u8]) {
    let w = left.len();
    let mut fwd = [0u8; D];
    for x in 0..w {
        let cell = &mut out[x * d_count..(x + 1) * d_count];
        let l = left[x];
        if D > 0 && x + 1 >= D {
            // Full window right[x - D + 1 ..= x]: count forward, then store reversed
            // (cell[d] pairs with right[x - d]).
            let win: &[u64; D] = right[x + 1 - D..=x].try_into().expect("D values");
            for j in 0..D {
                fwd[j] = (l ^ win[j]).count_ones() as u8;
            }
            for d in 0..D {
                cell[d] = fwd[D - 1 - d];
            }
            continue;
        }
        let valid = d_count.min(x + 1);
        for (d, c) in cell[..valid].iter_mut().enumerate() {
            *c = (l ^ right[x - d]).count_ones() as u8;
        }
        cell[valid..].fill(MAX_COST);
    }
}

/// The whole cost volume, `[y][x][d]`, rows in parallel.
pub fn cost_volume(left: &[u64], right: &[u64], w: usize, d_count: usize) -> Vec<u8> {
    let mut out = Vec::new();
    cost_volume_into(left, right, w, d_count, &mut out);
    out
}

/// [`cost_volume`] into a reused buffer (every element is overwritten).
pub fn cost_volume_into(left: &[u64], right: &[u64], w: usize, d_count: usize, out: &mut Vec<u8>) {
    crate::mem::resize(out, left.len() * d_count, 0);
    out.par_chunks_mut(w * d_count)
        .zip(left.par_chunks(w).zip(right.par_chunks(w)))
        .for_each(|(o, (l, r))| cost_row(l, r, d_count, o));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn census_bits_by_hand() {
        // A 9x7 image whose centre (4, 3) is 100 and whose pixels are brighter (200) except
        // the top-left corner (0, 0), which is 0: only bit 0 (dx = -4, dy = -3) is set.
        let mut img = GrayImage::from_pixel(9, 7, image::Luma([200]));
        img.put_pixel(4, 3, image::Luma([100]));
        img.put_pixel(0, 0, image::Luma([0]));
        let c = census(&img);
        assert_eq!(c[3 * 9 + 4], 1);
        // The same pattern darker everywhere (gain change) keeps the descriptor.
        let dark = GrayImage::from_fn(9, 7, |x, y| image::Luma([img.get_pixel(x, y).0[0] / 2]));
        assert_eq!(census(&dark)[3 * 9 + 4], 1);
    }

    #[test]
    fn census_is_its_definition() {
        // Random images against the descriptor written out per pixel (neighbours in row
        // order, the centre skipped, edge pixels repeated outside the image), at widths under
        // and over the AVX-512 block of 64 and between blocks, with the default window and
        // two others.
        let mut rng = 11u32;
        for (w, h) in [(150, 9), (64, 8), (70, 7), (9, 12)] {
            let img = GrayImage::from_fn(w, h, |_, _| {
                rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                // Few levels, so that ties (not darker) are common.
                image::Luma([((rng >> 16) % 7 * 40) as u8])
            });
            for (ww, wh) in [(9, 7), (5, 5), (7, 9)] {
                let mut got = Vec::new();
                census_window_into(&img, ww, wh, &mut got);
                let at = |x: i32, y: i32| {
                    img.get_pixel(
                        x.clamp(0, w as i32 - 1) as u32,
                        y.clamp(0, h as i32 - 1) as u32,
                    )
                    .0[0]
                };
                for y in 0..h as i32 {
                    for x in 0..w as i32 {
                        let (rx, ry) = (ww as i32 / 2, wh as i32 / 2);
                        let mut want = 0u64;
                        let mut bit = 0;
                        for dy in -ry..=ry {
                            for dx in -rx..=rx {
                                if (dx, dy) != (0, 0) {
                                    want |= ((at(x + dx, y + dy) < at(x, y)) as u64) << bit;
                                    bit += 1;
                                }
                            }
                        }
                        assert_eq!(
                            got[(y * w as i32 + x) as usize],
                            want,
                            "{w}x{h} {ww}x{wh} ({x}, {y})"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn fixed_size_cost_rows_equal_the_general_one() {
        let mut rng = 3u64;
        let mut v = || {
            (0..90)
                .map(|_| {
                    rng = rng.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
                    rng >> 2
                })
                .collect::<Vec<u64>>()
        };
        let (l, r) = (v(), v());
        let (mut a, mut b) = (vec![0u8; 90 * 16], vec![0u8; 90 * 16]);
        cost_row_impl::<16>(&l, &r, 16, &mut a);
        cost_row_impl::<0>(&l, &r, 16, &mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn cost_is_hamming_distance() {
        let left = [0b1011u64, 0b1111, 0];
        let right = [0b0001u64, 0b1011, 0b1111];
        let mut out = [0u8; 6];
        cost_row(&left, &right, 2, &mut out);
        // x = 0: d = 0 -> |1011 ^ 0001| = 2; d = 1 is outside -> 62.
        // x = 1: d = 0 -> 1111 ^ 1011 = 1; d = 1 -> 1111 ^ 0001 = 3.
        // x = 2: d = 0 -> 0 ^ 1111 = 4; d = 1 -> 0 ^ 1011 = 3.
        assert_eq!(out, [2, 62, 1, 3, 4, 3]);
    }
}
