//! The ground filter's raster primitives (sliding extrema, disk morphology, local planes,
//! inpainting) against brute force.

use pointd::algo::NoProgress;
use pointd::algo::ground::{Extremum, Grid, inpaint, local_plane, morph, sliding};

#[test]
fn sliding_matches_brute_force() {
    let src: Vec<f64> = (0..37).map(|i| ((i * 7919) % 31) as f64).collect();
    for w in 0..12 {
        for ext in [Extremum::Min, Extremum::Max] {
            let mut acc = vec![ext.identity(); src.len()];
            let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
            sliding(&src, w, ext, &mut acc, &mut a, &mut b, &mut c);
            for (x, &got) in acc.iter().enumerate() {
                let lo = x.saturating_sub(w);
                let hi = (x + w).min(src.len() - 1);
                let want = src[lo..=hi]
                    .iter()
                    .copied()
                    .fold(ext.identity(), |m, v| ext.pick(m, v));
                assert_eq!(got, want, "w={w} x={x}");
            }
        }
    }
}

#[test]
fn morph_matches_brute_force_disk() {
    let g = Grid {
        nx: 13,
        ny: 9,
        cell: 1.0,
    };
    let z: Vec<f64> = (0..g.nx * g.ny)
        .map(|i| ((i * 104729) % 53) as f64)
        .collect();
    for r in 1..6 {
        let e = morph(&z, &g, r, Extremum::Min, &NoProgress).unwrap();
        for y in 0..g.ny as i64 {
            for x in 0..g.nx as i64 {
                let mut m = f64::INFINITY;
                for sy in 0..g.ny as i64 {
                    for sx in 0..g.nx as i64 {
                        let d2 = (sx - x).pow(2) + (sy - y).pow(2);
                        if d2 <= (r * r) as i64 {
                            m = m.min(z[(sy * g.nx as i64 + sx) as usize]);
                        }
                    }
                }
                assert_eq!(e[(y * g.nx as i64 + x) as usize], m, "r={r} ({x},{y})");
            }
        }
    }
}

#[test]
fn local_plane_fits_planes_and_survives_degenerate_neighbours() {
    let p = [10.0, 20.0, 0.0];
    let plane = |x: f64, y: f64| 3.0 + 0.5 * x - 0.25 * y;
    let nb: Vec<[f64; 3]> = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.5), (0.3, -1.2), (2.0, 2.0)]
        .iter()
        .map(|&(dx, dy)| [p[0] + dx, p[1] + dy, plane(p[0] + dx, p[1] + dy)])
        .collect();
    let (h, s) = local_plane(&p, nb.iter().copied()).unwrap();
    assert!((h - plane(p[0], p[1])).abs() < 1e-6, "{h}");
    assert!(
        (s - (0.5f64.powi(2) + 0.25f64.powi(2)).sqrt()).abs() < 1e-6,
        "{s}"
    );
    // Collinear: the slope across the line is 0, the height along it is still exact.
    let line: Vec<[f64; 3]> = (1..6)
        .map(|i| [p[0] + i as f64, p[1], 0.1 * i as f64])
        .collect();
    let (h, s) = local_plane(&p, line.into_iter()).unwrap();
    assert!(h.abs() < 1e-6 && (s - 0.1).abs() < 1e-6, "{h} {s}");
    // Coincident: the mean height, slope 0.
    let same = vec![[p[0], p[1], 2.0]; 4];
    let (h, s) = local_plane(&p, same.into_iter()).unwrap();
    assert!((h - 2.0).abs() < 1e-9 && s.abs() < 1e-9, "{h} {s}");
    assert_eq!(local_plane(&p, nb[..2].iter().copied()), None);
}

#[test]
fn inpaint_reproduces_a_plane() {
    let g = Grid {
        nx: 40,
        ny: 30,
        cell: 1.0,
    };
    let plane = |x: usize, y: usize| 2.0 + 0.1 * x as f64 - 0.05 * y as f64;
    let mut v: Vec<f64> = (0..g.nx * g.ny)
        .map(|c| {
            let (x, y) = (c % g.nx, c / g.nx);
            // Known: the border and a sparse lattice; a big hole in the middle.
            let hole = (10..30).contains(&x) && (8..22).contains(&y);
            if !hole && (x % 3 == 0 || y % 4 == 0) {
                plane(x, y)
            } else {
                f64::NAN
            }
        })
        .collect();
    inpaint(&mut v, &g, &NoProgress).unwrap();
    for (c, &got) in v.iter().enumerate() {
        let want = plane(c % g.nx, c / g.nx);
        assert!((got - want).abs() < 0.05, "cell {c}: {got} vs {want}");
    }
}
