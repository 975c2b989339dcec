/*
 * ondevice_main.c - runs the shipped NAME_selftest.h on the emulated Cortex-M, as firmware
 * would at start-up, and reports through semihosting: "ondevice: F failed, first I".
 */
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#define HC_POLICY_SELFTEST_IMPLEMENTATION
#include "hc_policy_selftest.h"

void hc_write(const char *text);  /* startup.c: semihosting SYS_WRITE0 */
void hc_exit(int failed);         /* startup.c: semihosting SYS_EXIT */

/* Decimal text of v into buf (at least 12 bytes). */
static char *format_int(char *buf, int v)
{
    char tmp[12];
    int n = 0, i = 0;
    unsigned int u = v < 0 ? 0u - (unsigned int)v : (unsigned int)v;
    do {
        tmp[n++] = (char)('0' + (int)(u % 10u));
        u /= 10u;
    } while (u != 0u);
    if (v < 0) {
        buf[i++] = '-';
    }
    while (n > 0) {
        buf[i++] = tmp[--n];
    }
    buf[i] = '\0';
    return buf;
}

int main(void)
{
    char number[12];
    int first;
    int failed = hc_policy_selftest(&first);
    hc_write("ondevice: ");
    hc_write(format_int(number, failed));
    hc_write(" failed, first ");
    hc_write(format_int(number, first));
    hc_write("\n");
    hc_exit(failed != 0);
    return 0;
}
