/*
 * s2m_frame: reference encoder of the Step2Motion insole serial protocol, version 1.
 *
 * What an insole's microcontroller compiles: C99, freestanding (stdint.h and stddef.h only),
 * no malloc, no stdio. firmware_bridge/protocol.py is the specification and PROTOCOL.md the
 * prose; the host test (tests/test_firmware_c.py) checks both encoders agree byte for byte.
 *
 * Usage, once per sample and side:
 *     uint8_t wire[S2M_WIRE_MAX];
 *     size_t n = s2m_encode(&sample, wire, sizeof wire);   // 0 on a bad argument
 *     uart_write(wire, n);
 */
#ifndef S2M_FRAME_H
#define S2M_FRAME_H

#include <stddef.h>
#include <stdint.h>

#define S2M_PROTOCOL_VERSION 1u
#define S2M_SIDE_LEFT 0u
#define S2M_SIDE_RIGHT 1u
#define S2M_CELLS 16u
#define S2M_FRAME_LEN 116u /* raw frame: 12 header + 100 payload + 4 CRC */
/* 0x00 + COBS (one overhead byte below 254 raw bytes) + 0x00 */
#define S2M_WIRE_MAX (S2M_FRAME_LEN + 3u)

typedef struct {
    uint8_t side;    /* S2M_SIDE_LEFT or S2M_SIDE_RIGHT */
    uint16_t seq;    /* +1 per sample of this side, wraps */
    uint64_t t_us;   /* device clock, microseconds; extend micros() with s2m_extend_us() */
    float pressure[S2M_CELLS]; /* N/cm^2 */
    float acc[3];    /* g, IMU frame */
    float gyro[3];   /* deg/s, IMU frame */
    float force;     /* N */
    float cop[2];    /* fraction of insole size, -0.5..0.5 */
} s2m_sample;

/* CRC-32/IEEE (zlib's crc32) of n bytes. */
uint32_t s2m_crc32(const uint8_t *data, size_t n);

/* The 116 raw bytes of the frame into out[S2M_FRAME_LEN]; returns S2M_FRAME_LEN, or 0 for a bad side. */
size_t s2m_pack(const s2m_sample *sample, uint8_t *out);

/* COBS of n bytes into out (capacity cap); returns the bytes written, or 0 if cap is too small. */
size_t s2m_cobs_encode(const uint8_t *raw, size_t n, uint8_t *out, size_t cap);

/* The wire bytes 0x00 + COBS(frame) + 0x00; returns their count, or 0 (bad side, cap < S2M_WIRE_MAX). */
size_t s2m_encode(const s2m_sample *sample, uint8_t *out, size_t cap);

/* Extends a wrapping 32-bit microsecond counter to 64 bits; call at least once per 71 minutes. */
uint64_t s2m_extend_us(uint32_t now32, uint64_t *state);

#endif /* S2M_FRAME_H */
