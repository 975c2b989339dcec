/*
 * pil_main.c - processor-in-the-loop firmware: the compiled controller, on an emulated board,
 * answers the host's observation frames (hcexport/targets/firmware/pil.py).
 *
 * Transport: semihosting. The firmware opens ":tt" for reading (QEMU's standard input) and for
 * writing (its standard output) and moves whole frames with SYS_READ and SYS_WRITE: one trap
 * per frame, on every board alike (no UART driver per board): `bkpt 0xab` on Cortex-M, the
 * `slli; ebreak; srai` sequence on RISC-V, `hlt #0xf000` on AArch64, whose parameter blocks are
 * of 64-bit words (uintptr_t here).
 *
 * Frames, both ways, little-endian, every field 4-byte aligned:
 *
 *     u32 magic "HCPL"   u16 type   u16 length   u32 seq   payload[length]   u32 crc
 *
 * crc is the CRC-32 (IEEE, zlib.crc32) of everything before it. Floats travel as their raw
 * float32 bits. The host numbers its frames 1, 2, ...; every answer carries the number of the
 * frame it answers. A bad frame (magic, type, length, crc or number) is answered with an error
 * frame naming the fault; the firmware then looks for the next magic.
 *
 *     host -> board                          board -> host
 *     'A' obs[OBS_DIM]                       'a' i32 k, u32 ticks, action[ACT_DIM]
 *     'L' obs[OBS_DIM]                       'l' i32 k, u32 ticks, logits[NUM_SUBPOLICIES]
 *     'S' i32 k, obs[OBS_DIM]                's' i32 code, u32 ticks, action[ACT_DIM]
 *     'P' (nothing): ping                    'p' (nothing): the cost of the frame exchange alone
 *     'Q' (nothing): stop                    'q' (nothing), then SYS_EXIT
 *                                            'H' (seq 0, at start-up) hello: see send_hello
 *                                            'E' u32 fault, u32 seq received, u32 seq expected
 *
 * ticks are the board's counter around the one call: SysTick ticks on Cortex-M (processor clock,
 * counting down), minstret on RISC-V, PMCCNTR_EL0 on AArch64 (both counting up; QEMU 7.2 counts
 * them in ns of virtual time). Under QEMU's -icount shift=0 one instruction is one nanosecond,
 * so the host turns ticks into emulated instructions with the calibration of the hello frame (a
 * loop of a known instruction count; where a tick is one instruction, the cost of reading the
 * counter, timed on an empty pair of reads, is taken off the calibration).
 *
 * The C prefix of the policy comes from the command line (-DHC_PIL_NAME=NAME -DHC_PIL_MACRO=
 * NAME_in_capitals -DHC_PIL_HEADER="NAME.h" -DNAME_IN_CAPITALS_IMPLEMENTATION); without them, hc_policy.
 */
#include <stddef.h>
#include <stdint.h>

#ifndef HC_PIL_NAME
#define HC_PIL_NAME hc_policy
#define HC_PIL_MACRO HC_POLICY
#define HC_PIL_HEADER "hc_policy.h"
#define HC_POLICY_IMPLEMENTATION
#endif
#include HC_PIL_HEADER

#define HC_PIL_CAT2(a, b) a##b
#define HC_PIL_CAT(a, b) HC_PIL_CAT2(a, b)
#define PIL_FN(suffix) HC_PIL_CAT(HC_PIL_NAME, suffix)
#define PIL_M(suffix) HC_PIL_CAT(HC_PIL_MACRO, suffix)
#define OBS_DIM PIL_M(_OBS_DIM)
#define ACT_DIM PIL_M(_ACT_DIM)
#define NUM_SUBPOLICIES PIL_M(_NUM_SUBPOLICIES)

#define PIL_PROTOCOL 1u
#define PIL_MAGIC 0x4C504348u /* the bytes "HCPL" */
#define PIL_HEADER_BYTES 12u
#define PIL_OUT_FLOATS (ACT_DIM > NUM_SUBPOLICIES ? ACT_DIM : NUM_SUBPOLICIES)
#define PIL_IN_MAX (4u + 4u * OBS_DIM)
#define PIL_OUT_MAX (8u + 4u * PIL_OUT_FLOATS)

/* Error frame faults (pil.py's FAULTS names them). */
#define PIL_BAD_MAGIC 1u
#define PIL_BAD_TYPE 2u
#define PIL_BAD_LENGTH 3u
#define PIL_BAD_CRC 4u
#define PIL_BAD_SEQ 5u

#define SYS_OPEN 0x01u
#define SYS_WRITE 0x05u
#define SYS_READ 0x06u
#define OPEN_READ 0u  /* "r" */
#define OPEN_WRITE 4u /* "w" */

#define CALIBRATION_LOOPS 4194304u /* 2 instructions each: 8.4 M, a clock to better than 1 kHz */

int main(void); /* called by hc_reset_handler (the board's start-up) */
void hc_write(const char *text);

#if defined(__arm__)

/* SysTick (ARMv6-M and ARMv7-M): 24 bits, counting down. */
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define SYST_MASK 0x00FFFFFFu
#define TIMER_READ() SYST_CVR
#define TIMER_TICKS(t0, t1) (((t0) - (t1)) & SYST_MASK)

static void timer_start(void)
{
    SYST_RVR = SYST_MASK;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* enable, processor clock, no interrupt */
}

static uintptr_t semihost(uint32_t op, const void *arg)
{
    register uint32_t r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

/* SysTick ticks of a loop of 2 * CALIBRATION_LOOPS instructions (subs, bne). */
static uint32_t calibrate(void)
{
    register uint32_t n __asm__("r0") = CALIBRATION_LOOPS;
    uint32_t t0 = SYST_CVR, t1;
#if defined(__thumb2__)
    __asm__ volatile("1:\n\tsubs %0, %0, #1\n\tbne 1b" : "+l"(n) : : "cc", "memory");
#else /* ARMv6-M: GCC's inline assembly is in divided syntax, where this sub sets the flags */
    __asm__ volatile("1:\n\tsub %0, #1\n\tbne 1b" : "+l"(n) : : "cc", "memory");
#endif
    t1 = SYST_CVR;
    return (t0 - t1) & SYST_MASK;
}

#elif defined(__riscv)

/* minstret, machine mode, its low 32 bits, counting up. */
static uint32_t timer_read(void)
{
    uint32_t v;
    __asm__ volatile(".option push\n\t.option arch, +zicsr\n\tcsrr %0, minstret\n\t.option pop" : "=r"(v));
    return v;
}
#define TIMER_READ() timer_read()
#define TIMER_TICKS(t0, t1) ((t1) - (t0))

static void timer_start(void)
{
}

static uintptr_t semihost(uintptr_t op, const void *arg)
{
    register uintptr_t a0 __asm__("a0") = op;
    register const void *a1 __asm__("a1") = arg;
    __asm__ volatile(".option push\n\t.option norvc\n\t.balign 16\n\t"
                     "slli x0, x0, 0x1f\n\tebreak\n\tsrai x0, x0, 7\n\t.option pop"
                     : "+r"(a0)
                     : "r"(a1)
                     : "memory");
    return a0;
}

/* Ticks of a loop of 2 * CALIBRATION_LOOPS instructions (addi, bnez), less those of an empty
 * pair of reads: the loop's instructions exactly, one tick each. */
static uint32_t calibrate(void)
{
    uint32_t n = CALIBRATION_LOOPS, a, b, c;
    __asm__ volatile(".option push\n\t.option arch, +zicsr\n\t"
                     "csrr %1, minstret\n\tcsrr %2, minstret\n\t"
                     "1:\n\taddi %0, %0, -1\n\tbnez %0, 1b\n\t"
                     "csrr %3, minstret\n\t.option pop"
                     : "+r"(n), "=&r"(a), "=&r"(b), "=&r"(c)
                     :
                     : "memory");
    return (c - b) - (b - a);
}

#elif defined(__aarch64__)

/* PMCCNTR_EL0 at EL1, its low 32 bits, counting up. */
static uint32_t timer_read(void)
{
    uint64_t v;
    __asm__ volatile("isb\n\tmrs %0, pmccntr_el0" : "=r"(v));
    return (uint32_t)v;
}
#define TIMER_READ() timer_read()
#define TIMER_TICKS(t0, t1) ((t1) - (t0))

static void timer_start(void)
{
    uint64_t pmcr;
    __asm__ volatile("mrs %0, pmcr_el0" : "=r"(pmcr));
    __asm__ volatile("msr pmcr_el0, %0\n\tmsr pmcntenset_el0, %1\n\tisb" : : "r"(pmcr | 1u),
                     "r"((uint64_t)1u << 31));
}

static uintptr_t semihost(uintptr_t op, const void *arg)
{
    register uintptr_t x0 __asm__("x0") = op;
    register const void *x1 __asm__("x1") = arg;
    __asm__ volatile("hlt #0xf000" : "+r"(x0) : "r"(x1) : "memory");
    return x0;
}

/* As on RISC-V: a loop of 2 * CALIBRATION_LOOPS instructions (subs, b.ne), less an empty pair
 * of reads. */
static uint32_t calibrate(void)
{
    uint64_t n = CALIBRATION_LOOPS, a, b, c;
    __asm__ volatile("mrs %1, pmccntr_el0\n\tmrs %2, pmccntr_el0\n\t"
                     "1:\n\tsubs %0, %0, #1\n\tb.ne 1b\n\t"
                     "mrs %3, pmccntr_el0"
                     : "+r"(n), "=&r"(a), "=&r"(b), "=&r"(c)
                     :
                     : "cc", "memory");
    return (uint32_t)((c - b) - (b - a));
}

#else
#error "pil_main.c runs on Cortex-M, RISC-V and AArch64 boards"
#endif

/* A float's bits and back, through a union (C99): hc_runtime.h's hc_float_bits is not in the
 * int8 header's runtime (hc_runtime_q.h), and this file builds against either header. */
static uint32_t pil_float_bits(float x)
{
    union { float f; uint32_t u; } v;
    v.f = x;
    return v.u;
}

static float pil_bits_float(uint32_t u)
{
    union { float f; uint32_t u; } v;
    v.u = u;
    return v.f;
}

static uintptr_t tt_in, tt_out;
static uint8_t in_frame[PIL_HEADER_BYTES + PIL_IN_MAX + 4u];
static uint8_t out_frame[PIL_HEADER_BYTES + PIL_OUT_MAX + 4u];

static uintptr_t open_tt(uint32_t mode)
{
    static const char tt[] = ":tt";
    uintptr_t block[3]; /* semihosting's parameter blocks: 32-bit words, 64-bit on AArch64 */
    block[0] = (uintptr_t)tt;
    block[1] = mode;
    block[2] = 3u;
    return semihost(SYS_OPEN, block);
}

/* Reads exactly n bytes (a pipe may return fewer per call); 0 when the host has closed it. */
static int read_bytes(uint8_t *dst, uint32_t n)
{
    uintptr_t block[3];
    uint32_t got = 0u;
    while (got < n) {
        uintptr_t left;
        block[0] = tt_in;
        block[1] = (uintptr_t)(dst + got);
        block[2] = n - got;
        left = semihost(SYS_READ, block);
        if (left >= n - got) {
            return 0; /* end of file, or an error */
        }
        got += (n - got) - (uint32_t)left;
    }
    return 1;
}

static void write_bytes(const uint8_t *src, uint32_t n)
{
    uintptr_t block[3];
    block[0] = tt_out;
    block[1] = (uintptr_t)src;
    block[2] = n;
    (void)semihost(SYS_WRITE, block);
}

static uint32_t crc32_bytes(const uint8_t *p, uint32_t n)
{
    uint32_t crc = 0xFFFFFFFFu, i;
    unsigned bit;
    for (i = 0u; i < n; ++i) {
        crc ^= p[i];
        for (bit = 0u; bit < 8u; ++bit) {
            crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
        }
    }
    return crc ^ 0xFFFFFFFFu;
}

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

/* Sends out_frame with its payload (already at out_frame + PIL_HEADER_BYTES) of n bytes. */
static void send(uint32_t type, uint32_t seq, uint32_t n)
{
    put_u32(out_frame, PIL_MAGIC);
    put_u32(out_frame + 4, type | (n << 16));
    put_u32(out_frame + 8, seq);
    put_u32(out_frame + PIL_HEADER_BYTES + n, crc32_bytes(out_frame, PIL_HEADER_BYTES + n));
    write_bytes(out_frame, PIL_HEADER_BYTES + n + 4u);
}

static void send_error(uint32_t fault, uint32_t seq, uint32_t expected)
{
    put_u32(out_frame + PIL_HEADER_BYTES, fault);
    put_u32(out_frame + PIL_HEADER_BYTES + 4, seq);
    put_u32(out_frame + PIL_HEADER_BYTES + 8, expected);
    send('E', seq, 12u);
}

static void put_answer(int k, uint32_t ticks, const float *x, uint32_t n)
{
    uint32_t i;
    put_u32(out_frame + PIL_HEADER_BYTES, (uint32_t)k);
    put_u32(out_frame + PIL_HEADER_BYTES + 4, ticks);
    for (i = 0u; i < n; ++i) {
        put_u32(out_frame + PIL_HEADER_BYTES + 8u + 4u * i, pil_float_bits(x[i]));
    }
}

/* Hello: u32 protocol, obs_dim, act_dim, num_subpolicies, tables crc (computed now), tables crc
 * (HC_..._TABLES_CRC32, as generated), calibration instructions, calibration ticks. */
static void send_hello(void)
{
    const uint32_t ticks = calibrate();
    uint8_t *p = out_frame + PIL_HEADER_BYTES;
    put_u32(p, PIL_PROTOCOL);
    put_u32(p + 4, OBS_DIM);
    put_u32(p + 8, ACT_DIM);
    put_u32(p + 12, NUM_SUBPOLICIES);
    put_u32(p + 16, PIL_FN(_tables_crc32)());
    put_u32(p + 20, PIL_M(_TABLES_CRC32));
    put_u32(p + 24, 2u * CALIBRATION_LOOPS);
    put_u32(p + 28, ticks);
    send('H', 0u, 32u);
}

static uint32_t payload_bytes(uint32_t type)
{
    switch (type) {
    case 'A':
    case 'L':
        return 4u * OBS_DIM;
    case 'S':
        return 4u + 4u * OBS_DIM;
    case 'P':
    case 'Q':
        return 0u;
    default:
        return 0xFFFFFFFFu;
    }
}

/* Reads up to a magic word, sliding one byte at a time; 0 when the host has closed. */
static int find_magic(void)
{
    if (!read_bytes(in_frame, 4u)) {
        return 0;
    }
    while (get_u32(in_frame) != PIL_MAGIC) {
        in_frame[0] = in_frame[1];
        in_frame[1] = in_frame[2];
        in_frame[2] = in_frame[3];
        if (!read_bytes(in_frame + 3, 1u)) {
            return 0;
        }
    }
    return 1;
}

int main(void)
{
    uint32_t expected = 1u;
    float obs[OBS_DIM], out[PIL_OUT_FLOATS];

    tt_in = open_tt(OPEN_READ);
    tt_out = open_tt(OPEN_WRITE);
    if (tt_in == (uintptr_t)-1 || tt_out == (uintptr_t)-1) {
        hc_write("pil: cannot open :tt through semihosting\n");
        return 1;
    }
    timer_start();
    send_hello();
    for (;;) {
        uint32_t word, type, length, seq, need, i, t0, t1;
        const uint8_t *payload = in_frame + PIL_HEADER_BYTES;
        int k;

        if (!read_bytes(in_frame, 4u)) {
            return 0;
        }
        if (get_u32(in_frame) != PIL_MAGIC) {
            send_error(PIL_BAD_MAGIC, 0u, expected);
            if (!find_magic()) {
                return 0;
            }
        }
        if (!read_bytes(in_frame + 4, 8u)) {
            return 0;
        }
        word = get_u32(in_frame + 4);
        type = word & 0xFFFFu;
        length = word >> 16;
        seq = get_u32(in_frame + 8);
        need = payload_bytes(type);
        if (need == 0xFFFFFFFFu || length != need) {
            send_error(need == 0xFFFFFFFFu ? PIL_BAD_TYPE : PIL_BAD_LENGTH, seq, expected);
            continue;
        }
        if (!read_bytes(in_frame + PIL_HEADER_BYTES, length + 4u)) {
            return 0;
        }
        if (crc32_bytes(in_frame, PIL_HEADER_BYTES + length) != get_u32(in_frame + PIL_HEADER_BYTES + length)) {
            send_error(PIL_BAD_CRC, seq, expected);
            continue;
        }
        if (seq != expected) {
            send_error(PIL_BAD_SEQ, seq, expected);
            continue;
        }
        expected = seq + 1u;
        if (type == 'P') {
            send('p', seq, 0u);
            continue;
        }
        if (type == 'Q') {
            send('q', seq, 0u);
            return 0;
        }
        if (type == 'S') {
            payload += 4;
        }
        for (i = 0u; i < OBS_DIM; ++i) {
            obs[i] = pil_bits_float(get_u32(payload + 4u * i));
        }
        /* The timed region: the one call, between two reads of the counter. */
        if (type == 'A') {
            t0 = TIMER_READ();
            k = PIL_FN(_act)(obs, out);
            t1 = TIMER_READ();
            put_answer(k, TIMER_TICKS(t0, t1), out, ACT_DIM);
            send('a', seq, 8u + 4u * ACT_DIM);
        } else if (type == 'L') {
            t0 = TIMER_READ();
            k = PIL_FN(_logits)(obs, out);
            t1 = TIMER_READ();
            put_answer(k, TIMER_TICKS(t0, t1), out, NUM_SUBPOLICIES);
            send('l', seq, 8u + 4u * NUM_SUBPOLICIES);
        } else {
            const int forced = (int)get_u32(in_frame + PIL_HEADER_BYTES);
            t0 = TIMER_READ();
            k = PIL_FN(_act_subpolicy)(forced, obs, out);
            t1 = TIMER_READ();
            put_answer(k, TIMER_TICKS(t0, t1), out, ACT_DIM);
            send('s', seq, 8u + 4u * ACT_DIM);
        }
    }
}
