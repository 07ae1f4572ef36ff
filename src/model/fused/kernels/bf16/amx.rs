//! The AMX block kernel: `tdpbf16ps` on the 2 x 2 output tiles of a 32 x 32 block, each
//! task on its own tile configuration.

use super::block::{BlockIo, BlockKernel, Sweep};
use super::detect::amx_available;
use super::packing::TILE_ROWS;

/// This thread's tile registers, configured for the 16 x 64-byte tiles of the layouts
/// above; released when dropped. Only [`Tiles::start`] creates one, and only after
/// [`amx_available`] returned true.
pub(super) struct Tiles {
    /// Not `Send`: the tile configuration belongs to the thread that loaded it.
    _thread: std::marker::PhantomData<*const ()>,
}

/// The 64-byte operand of `ldtilecfg`: palette 1, eight tiles of 16 rows x 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl BlockKernel for Tiles {
    fn start() -> Self {
        assert!(amx_available(), "AMX tiles used without AMX");
        let mut cfg = TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        };
        for t in 0..8 {
            cfg.colsb[t] = 64;
            cfg.rows[t] = TILE_ROWS as u8;
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AMX-TILE and the OS granted the tile state (checked above);
        // `cfg` is a valid palette-1 configuration (every tile within 16 rows x 64 bytes)
        // read from 64 aligned bytes. `ldtilecfg` writes no memory and no general register.
        unsafe {
            std::arch::asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly));
        }
        Self {
            _thread: std::marker::PhantomData,
        }
    }

    unsafe fn run(&self, first: &Sweep, second: Option<&Sweep>, io: &BlockIo) {
        let (a, b) = (first.a, first.b);
        let (base_a, base_b) = (a.pairs.as_ptr(), b.pairs.as_ptr());
        // What the kernel reads from memory (the general registers are too few for all of
        // it), by byte offset: [0] [8] [16] [24] the second sweep's start pointers (`a`'s
        // two strips, then `b`'s), [32] its tile count (0: none), [40] [48] both operands'
        // steps along `K` in bytes, [56] [64] the first rows the C tiles load from (rows
        // `0 .. 16`, then `16 .. 32`, of the left column half), [72] the offset of the
        // right column half, [80] the C tiles' load stride.
        let mut plan = [0usize; 11];
        if let Some(s) = second {
            // SAFETY: offsets inside the operands' slices (the caller's contract).
            plan[..5].copy_from_slice(&unsafe {
                [
                    base_a.add(s.a.first) as usize,
                    base_a.add(s.a.first + s.a.next) as usize,
                    base_b.add(s.b.first) as usize,
                    base_b.add(s.b.first + s.b.next) as usize,
                    s.k_blocks,
                ]
            });
        }
        plan[5] = a.k_step * 4;
        plan[6] = b.k_step * 4;
        plan[7] = io.src as usize;
        plan[8] = io.src as usize + 16 * io.lds * 4;
        plan[9] = io.half * 4;
        plan[10] = io.lds * 4;
        #[cfg(target_arch = "x86_64")]
        // SAFETY: tiles are configured (`Tiles::start`) as 16 rows x 64 bytes (16 pairs,
        // or 16 f32). The block loads the four C tiles, runs both sweeps on them and
        // stores them, so no tile register is assumed to keep a value from another asm
        // block (tile registers cannot be named as operands). Each C tile load reads the
        // 16 rows of 64 bytes `io` names at `src` (`plan` [56] to [80]), and each store
        // writes those it names at `c` (row stride `ldc`): valid by the caller's contract.
        // Each operand tile load reads 16 rows of 16 pairs at its operand's stride, from
        // `first (+ next) + kb k_step` for kb < k_blocks of each sweep: inside the
        // operand's slice by the caller's contract (the second sweep's pointers, count
        // and both steps come from `plan`, a live local read only). No other memory is
        // touched, the stack is not used, and only the named registers change (and the
        // flags).
        unsafe {
            std::arch::asm!(
                // The C tiles: both column halves of rows `0 .. 16`, then of `16 .. 32`.
                "mov {t}, [{plan} + 56]",
                "mov {lds}, [{plan} + 80]",
                "tileloadd tmm0, [{t} + {lds}*1]",
                "add {t}, [{plan} + 72]",
                "tileloadd tmm1, [{t} + {lds}*1]",
                "mov {t}, [{plan} + 64]",
                "tileloadd tmm2, [{t} + {lds}*1]",
                "add {t}, [{plan} + 72]",
                "tileloadd tmm3, [{t} + {lds}*1]",
                "xor {t}, {t}",
                "2:",
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloadd tmm5, [{a1} + {sa}*1]",
                "tileloadd tmm6, [{b0} + {sb}*1]",
                "tileloadd tmm7, [{b1} + {sb}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "add {a0}, [{plan} + 40]",
                "add {a1}, [{plan} + 40]",
                "add {b0}, [{plan} + 48]",
                "add {b1}, [{plan} + 48]",
                "dec {kb}",
                "jnz 2b",
                // The second sweep, once: `t` marks it started.
                "test {t}, {t}",
                "jnz 3f",
                "mov {t}, 1",
                "mov {kb}, [{plan} + 32]",
                "test {kb}, {kb}",
                "jz 3f",
                "mov {a0}, [{plan}]",
                "mov {a1}, [{plan} + 8]",
                "mov {b0}, [{plan} + 16]",
                "mov {b1}, [{plan} + 24]",
                "jmp 2b",
                "3:",
                "tilestored [{c} + {ldc}*1], tmm0",
                "lea {t}, [{c} + 64]",
                "tilestored [{t} + {ldc}*1], tmm1",
                "mov {t}, {ldc}",
                "shl {t}, 4",
                "add {t}, {c}",
                "tilestored [{t} + {ldc}*1], tmm2",
                "add {t}, 64",
                "tilestored [{t} + {ldc}*1], tmm3",
                c = in(reg) io.c,
                ldc = in(reg) io.ldc * 4,
                t = out(reg) _,
                lds = out(reg) _,
                plan = in(reg) plan.as_ptr(),
                a0 = inout(reg) base_a.add(a.first) => _,
                a1 = inout(reg) base_a.add(a.first + a.next) => _,
                b0 = inout(reg) base_b.add(b.first) => _,
                b1 = inout(reg) base_b.add(b.first + b.next) => _,
                sa = in(reg) a.stride * 4,
                sb = in(reg) b.stride * 4,
                kb = inout(reg) first.k_blocks => _,
                options(nostack),
            );
        }
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the tile state was configured by `start` on this thread (the type is not
        // `Send`); `tilerelease` returns it to the init state and touches nothing else.
        unsafe {
            std::arch::asm!("tilerelease", options(nostack, nomem));
        }
    }
}
