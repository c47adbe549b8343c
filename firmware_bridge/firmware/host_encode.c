/*
 * Host-side driver for the reference encoder (not firmware: it uses stdio).
 *
 *   host_encode frames   stdin: one sample per line, "side seq t_us" then 25 float bit patterns
 *                        in hex (pressure[16] acc[3] gyro[3] force cop[2]); stdout: the wire bytes.
 *   host_encode extend   stdin: 32-bit counter readings; stdout: s2m_extend_us of each, one per line.
 *   host_encode cobs     stdin: hex bytes of one raw buffer per line; stdout: its COBS, in hex.
 */
#include <inttypes.h>
#include <stdio.h>
#include <string.h>

#include "s2m_frame.h"

static float from_bits(uint32_t u) {
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

static int read_sample(s2m_sample *s) {
    unsigned side;
    unsigned seq;
    uint64_t t_us;
    uint32_t bits[25];
    float *dest[25];
    int i;
    if (scanf("%u %u %" SCNu64, &side, &seq, &t_us) != 3) {
        return 0;
    }
    for (i = 0; i < 25; ++i) {
        if (scanf("%" SCNx32, &bits[i]) != 1) {
            return -1;
        }
    }
    s->side = (uint8_t)side;
    s->seq = (uint16_t)seq;
    s->t_us = t_us;
    for (i = 0; i < 16; ++i) dest[i] = &s->pressure[i];
    for (i = 0; i < 3; ++i) dest[16 + i] = &s->acc[i];
    for (i = 0; i < 3; ++i) dest[19 + i] = &s->gyro[i];
    dest[22] = &s->force;
    dest[23] = &s->cop[0];
    dest[24] = &s->cop[1];
    for (i = 0; i < 25; ++i) *dest[i] = from_bits(bits[i]);
    return 1;
}

static int run_frames(void) {
    s2m_sample sample;
    uint8_t wire[S2M_WIRE_MAX];
    int status;
    while ((status = read_sample(&sample)) == 1) {
        size_t n = s2m_encode(&sample, wire, sizeof wire);
        if (n == 0) {
            fprintf(stderr, "host_encode: s2m_encode refused a sample (side %u)\n", sample.side);
            return 3;
        }
        fwrite(wire, 1, n, stdout);
    }
    return status < 0 ? 2 : 0;
}

static int run_extend(void) {
    uint64_t state = 0;
    uint32_t now32;
    while (scanf("%" SCNu32, &now32) == 1) {
        printf("%" PRIu64 "\n", s2m_extend_us(now32, &state));
    }
    return 0;
}

static int run_cobs(void) {
    static uint8_t raw[2048];
    static uint8_t out[2100];
    char line[5000];
    while (fgets(line, sizeof line, stdin)) {
        size_t n = 0, i, m;
        unsigned byte;
        const char *p = line;
        int used;
        while (n < sizeof raw && sscanf(p, "%2x%n", &byte, &used) == 1) {
            raw[n++] = (uint8_t)byte;
            p += used;
        }
        m = s2m_cobs_encode(raw, n, out, sizeof out);
        for (i = 0; i < m; ++i) printf("%02x", out[i]);
        printf("\n");
    }
    return 0;
}

int main(int argc, char **argv) {
    if (argc == 2 && strcmp(argv[1], "frames") == 0) return run_frames();
    if (argc == 2 && strcmp(argv[1], "extend") == 0) return run_extend();
    if (argc == 2 && strcmp(argv[1], "cobs") == 0) return run_cobs();
    fprintf(stderr, "usage: host_encode frames|extend|cobs < input\n");
    return 2;
}
