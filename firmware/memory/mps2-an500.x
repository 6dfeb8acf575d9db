/* QEMU `mps2-an500` (Arm MPS2 FPGA image AN500, Cortex-M7 with FPU), for the `qemu` feature only.
 *
 * QEMU maps 4 MiB of ZBT SSRAM1 at 0x0000_0000 (code, loaded from the ELF by `-kernel`) and 4 MiB of
 * SSRAM2/3 at 0x2000_0000. RAM is cut to the 128 KiB of the STM32H743's DTCM so that the image
 * links, and the stack is measured, under the same RAM budget as memory/stm32h743.x.
 */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 128K
}
