//! What this machine can run: AVX-512F and BW for the vector conversions, AVX512-BF16 for
//! the vector kernel, and Intel AMX for the tile kernel (the CPU's feature bits and the
//! operating system's permission to use the tile state), each detected once.

/// Whether the vector conversions can run (detected once).
pub(super) fn has_avx512bw() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether the AVX512-BF16 kernel can run here: the CPU and the operating system support
/// AVX-512F, AVX-512BW (the conversions) and AVX512-BF16 (`vdpbf16ps`). The environment
/// variable `GCTNET_NO_AVX512_BF16` (any value) turns it off.
pub fn avx512_bf16_available() -> bool {
    static READY: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *READY.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            std::env::var_os("GCTNET_NO_AVX512_BF16").is_none()
                && has_avx512bw()
                && std::arch::is_x86_feature_detected!("avx512bf16")
        }
        #[cfg(not(target_arch = "x86_64"))]
        false
    })
}

/// Whether AMX bf16 products can run here: the CPU reports AMX-BF16 and AMX-TILE
/// (CPUID leaf 7, EDX bits 22 and 24), and Linux granted this process the tile data state
/// (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`, requested once). The
/// environment variable `GCTNET_NO_AMX` (any value) turns it off.
pub fn amx_available() -> bool {
    static READY: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *READY.get_or_init(|| std::env::var_os("GCTNET_NO_AMX").is_none() && detect())
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    // SAFETY: CPUID is present on every x86-64 CPU; leaf 7 exists when leaf 0 reports it.
    // (Newer compilers treat `__cpuid` as safe; the block keeps older ones building.)
    #[allow(unused_unsafe)]
    let leaf7 = unsafe {
        if std::arch::x86_64::__cpuid(0).eax < 7 {
            return false;
        }
        std::arch::x86_64::__cpuid_count(7, 0)
    };
    let (amx_bf16, amx_tile) = (leaf7.edx >> 22 & 1 == 1, leaf7.edx >> 24 & 1 == 1);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    // The arch_prctl codes of the kernel's <asm/prctl.h> and the tile data's state
    // component (Intel SDM, XSAVE feature 18).
    const ARCH_GET_XCOMP_PERM: libc::c_long = 0x1022;
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM, 18) asks the kernel to let this process use
    // the AMX tile data state; it takes two integers and reads and writes no user memory.
    let request = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        )
    };
    if request != 0 {
        return false;
    }
    let mut granted: u64 = 0;
    // SAFETY: arch_prctl(ARCH_GET_XCOMP_PERM, &granted) writes the permitted feature mask,
    // 8 bytes, to `granted`, a live local `u64`.
    let status = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_GET_XCOMP_PERM,
            &mut granted as *mut u64,
        )
    };
    status == 0 && granted >> XFEATURE_XTILEDATA & 1 == 1
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}
