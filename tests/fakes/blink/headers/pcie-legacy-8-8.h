// Blink_C_wrapper.h: PCIe legacy interface (8-argument Create_SDK, 8-argument Write_image)
#ifdef BLINK_C_WRAPPER_EXPORTS
#define BLINK_C_WRAPPER_API __declspec(dllexport)
#else
#define BLINK_C_WRAPPER_API __declspec(dllimport)
#endif

extern "C" {
  BLINK_C_WRAPPER_API void Create_SDK(unsigned int SLM_bit_depth, unsigned int* n_boards_found,
                                      int *constructed_ok, int is_nematic_type, int RAM_write_enable,
                                      int use_GPU_if_available, int max_transient_frames,
                                      char* static_regional_lut_file);
  BLINK_C_WRAPPER_API void Delete_SDK();
  BLINK_C_WRAPPER_API const char* Get_last_error_message();
  BLINK_C_WRAPPER_API int Load_linear_LUT(int board);
  BLINK_C_WRAPPER_API void SLM_power(int power_state);
  BLINK_C_WRAPPER_API int Write_image(int board, unsigned char* image, unsigned int image_size, int wait_for_trigger, int flip_immediate,
                                      int output_pulse_image_flip, int output_pulse_image_refresh, unsigned int trigger_timeout_ms);
  BLINK_C_WRAPPER_API int ImageWriteComplete(int board, unsigned int trigger_timeout_ms);
  BLINK_C_WRAPPER_API int Load_LUT_file(int board, char* LUT_file);
  BLINK_C_WRAPPER_API double Read_SLM_temperature(int board);
  BLINK_C_WRAPPER_API int Get_image_width(int board);
  BLINK_C_WRAPPER_API int Get_image_height(int board);
  BLINK_C_WRAPPER_API int Get_image_depth(int board);
  BLINK_C_WRAPPER_API int Read_Serial_Number(int board);
}
