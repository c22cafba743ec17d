// Blink_C_wrapper.h: PCIe 1.1.4.870 interface (2-argument Create_SDK, 8-argument Write_image)
#define BLINK_C_WRAPPER_API __declspec(dllexport)
extern "C" {
  BLINK_C_WRAPPER_API void Create_SDK(unsigned int* n_boards_found, int *constructed_ok);
  BLINK_C_WRAPPER_API void Delete_SDK();
  BLINK_C_WRAPPER_API const char* Get_last_error_message();
  BLINK_C_WRAPPER_API int Write_image(int board, unsigned char* image, unsigned int image_size, int wait_for_trigger,
                                      int flip_immediate, int output_pulse_image_flip, int output_pulse_image_refresh, unsigned int trigger_timeout_ms);
  BLINK_C_WRAPPER_API int ImageWriteComplete(int board, unsigned int trigger_timeout_ms);
  BLINK_C_WRAPPER_API int Load_LUT_file(int board, char* LUT_file);
  BLINK_C_WRAPPER_API double Read_SLM_temperature(int board);
  BLINK_C_WRAPPER_API int Get_image_width(int board);
  BLINK_C_WRAPPER_API int Get_image_height(int board);
  BLINK_C_WRAPPER_API int Get_image_depth(int board);
  BLINK_C_WRAPPER_API int Read_Serial_Number(int board);
}
