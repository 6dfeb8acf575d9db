/* STM32H743-like memory map (RM0433): 2 MiB flash, 128 KiB DTCM, 512 KiB AXI SRAM.
 *
 * Flash (bank 1 + bank 2, 0x0800_0000) holds .vector_table, .text, .rodata (the RGCN weights,
 * decoded at compile time) and the load image of .data.
 *
 * RAM is the 128 KiB DTCM at 0x2000_0000: .data, .bss and the stack all live there (the stack
 * grows down from the top of DTCM). Why DTCM rather than the 512 KiB AXI SRAM:
 *   - it is zero-wait-state at the core clock and bypasses the L1 cache, which is where the
 *     actor's scratch (2 x 32 x 64 f32) and the graph belong;
 *   - it is clocked out of reset, so cortex-m-rt can zero .bss and copy .data before any clock
 *     or RAM-enable code runs;
 *   - the measured static RAM plus the measured peak stack fit with margin (firmware/README.md).
 * The catch: on the H7 general-purpose DMA cannot reach DTCM. A board support crate whose UART
 * driver uses DMA must put its DMA buffers in AXI SRAM (or D2 SRAM) with a link section of its
 * own; AXISRAM below is declared for exactly that. To move everything to AXI SRAM instead,
 * swap the ORIGIN/LENGTH of RAM for those of AXISRAM.
 */
MEMORY
{
  FLASH   : ORIGIN = 0x08000000, LENGTH = 2M
  RAM     : ORIGIN = 0x20000000, LENGTH = 128K  /* DTCM */
  AXISRAM : ORIGIN = 0x24000000, LENGTH = 512K  /* AXI SRAM, D1 domain: DMA-capable */
}
