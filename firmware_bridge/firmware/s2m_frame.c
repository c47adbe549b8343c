/* Reference encoder of the insole protocol: see s2m_frame.h and firmware_bridge/protocol.py. */
#include "s2m_frame.h"

/* Float bits through a union: defined behaviour in C99 (TC3) and needs no string.h. */
typedef union {
    float f;
    uint32_t u;
} float_bits;

typedef char s2m_float_is_32_bits[(sizeof(float) == 4) ? 1 : -1];

/* Little-endian stores byte by byte, so the encoder is right on big-endian cores too. */
static uint8_t *put_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
    return p + 2;
}

static uint8_t *put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
    return p + 4;
}

static uint8_t *put_u64(uint8_t *p, uint64_t v) {
    p = put_u32(p, (uint32_t)(v & 0xFFFFFFFFu));
    return put_u32(p, (uint32_t)(v >> 32));
}

static uint8_t *put_floats(uint8_t *p, const float *values, size_t n) {
    size_t i;
    for (i = 0; i < n; ++i) {
        float_bits bits;
        bits.f = values[i];
        p = put_u32(p, bits.u);
    }
    return p;
}

uint32_t s2m_crc32(const uint8_t *data, size_t n) {
    /* Bitwise, no table: 116 bytes per frame is cheap and saves 1 KiB of flash. */
    uint32_t crc = 0xFFFFFFFFu;
    size_t i;
    int bit;
    for (i = 0; i < n; ++i) {
        crc ^= data[i];
        for (bit = 0; bit < 8; ++bit) {
            crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
        }
    }
    return crc ^ 0xFFFFFFFFu;
}

size_t s2m_pack(const s2m_sample *sample, uint8_t *out) {
    uint8_t *p = out;
    if (sample->side > S2M_SIDE_RIGHT) {
        return 0;
    }
    *p++ = (uint8_t)S2M_PROTOCOL_VERSION;
    *p++ = sample->side;
    p = put_u16(p, sample->seq);
    p = put_u64(p, sample->t_us);
    p = put_floats(p, sample->pressure, S2M_CELLS);
    p = put_floats(p, sample->acc, 3);
    p = put_floats(p, sample->gyro, 3);
    p = put_floats(p, &sample->force, 1);
    p = put_floats(p, sample->cop, 2);
    p = put_u32(p, s2m_crc32(out, (size_t)(p - out)));
    return (size_t)(p - out);
}

size_t s2m_cobs_encode(const uint8_t *raw, size_t n, uint8_t *out, size_t cap) {
    size_t code_at = 0; /* where the current block's code byte goes */
    size_t w = 1;       /* next write position */
    uint8_t code = 1;   /* 1 + data bytes in the current block */
    size_t i;
    if (cap < 1) {
        return 0;
    }
    for (i = 0; i < n; ++i) {
        if (w >= cap) {
            return 0; /* both branches below write out[w] */
        }
        if (raw[i] == 0) {
            out[code_at] = code;
            code_at = w++;
            code = 1;
            continue;
        }
        out[w++] = raw[i];
        if (++code == 0xFFu) {
            /* 254 data bytes: a full block, no zero implied after it. */
            out[code_at] = code;
            if (i + 1 == n) {
                return w; /* canonical COBS: no empty block after a full one at the end */
            }
            if (w >= cap) {
                return 0;
            }
            code_at = w++;
            code = 1;
        }
    }
    out[code_at] = code;
    return w;
}

size_t s2m_encode(const s2m_sample *sample, uint8_t *out, size_t cap) {
    uint8_t raw[S2M_FRAME_LEN];
    size_t n;
    if (cap < S2M_WIRE_MAX || s2m_pack(sample, raw) != S2M_FRAME_LEN) {
        return 0;
    }
    out[0] = 0x00;
    n = s2m_cobs_encode(raw, S2M_FRAME_LEN, out + 1, cap - 2);
    if (n == 0) {
        return 0;
    }
    out[1 + n] = 0x00;
    return n + 2;
}

uint64_t s2m_extend_us(uint32_t now32, uint64_t *state) {
    uint32_t last32 = (uint32_t)(*state & 0xFFFFFFFFu);
    uint64_t high = *state - last32;
    if (now32 < last32) {
        high += (uint64_t)1 << 32; /* the 32-bit counter wrapped since the last call */
    }
    *state = high + now32;
    return *state;
}
