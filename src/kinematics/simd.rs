//! Run-time dispatch of a kernel to the widest vector width the CPU offers.

/// Defines `$name`, which runs `$body` compiled for AVX2 when the CPU has it (checked at
/// run time, once per call) and the baseline build otherwise. No FMA is enabled and no
/// sum is reordered, so both builds give the same bits; only the vector width differs.
macro_rules! simd_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident => $body:ident ($($a:ident: $t:ty),* $(,)?) -> $r:ty) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) -> $r {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn avx2($($a: $t),*) -> $r {
                    $body($($a),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports AVX2, checked on the line above.
                    return unsafe { avx2($($a),*) };
                }
            }
            $body($($a),*)
        }
    };
}

pub(crate) use simd_dispatch;
